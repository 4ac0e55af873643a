"""Positive-sequence data of the IEEE 13-node feeder, derived from the OpenDSS file shipped in ``data/``.

This is the documented conversion behind the built-in case: the case file states every line's
impedance in ohms, and ``tests`` check each against this derivation, so every number in the case
is traceable to ``IEEE13Nodeckt.dss``.

Balanced equivalent of a transposed line: Z1 = mean(self) - mean(mutual) of the phase impedance
matrix (and likewise for the shunt capacitance). Two-phase codes (603/604) use their 2x2 matrices;
that is how line 671-684 "made three-phase" gets its impedance.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources

import numpy as np

FT_PER_MILE = 5280.0


@dataclass(frozen=True)
class LineCode:
    name: str
    r_ohm_per_mile: np.ndarray
    x_ohm_per_mile: np.ndarray
    c_nf_per_mile: np.ndarray | None

    @staticmethod
    def _seq(m: np.ndarray) -> float:
        n = m.shape[0]
        if n == 1:
            return float(m[0, 0])
        diag = np.trace(m) / n
        off = (m.sum() - np.trace(m)) / (n * (n - 1))
        return float(diag - off)

    @property
    def z1_ohm_per_mile(self) -> complex:
        return complex(self._seq(self.r_ohm_per_mile), self._seq(self.x_ohm_per_mile))

    @property
    def c1_nf_per_mile(self) -> float:
        return 0.0 if self.c_nf_per_mile is None else self._seq(self.c_nf_per_mile)


def dss_text() -> str:
    return resources.files("sim_plant").joinpath("data/IEEE13Nodeckt.dss").read_text()


def _lower_triangle(text: str) -> np.ndarray:
    rows = [[float(v) for v in row.split()] for row in text.split("|")]
    n = len(rows)
    m = np.zeros((n, n))
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            m[i, j] = m[j, i] = v
    return m


def parse_linecodes(text: str | None = None) -> dict[str, LineCode]:
    """The matrix line codes ``mtx6xx`` of the DSS file (block comments are skipped)."""
    text = re.sub(r"/\*.*?\*/", "", dss_text() if text is None else text, flags=re.S)
    codes: dict[str, LineCode] = {}
    blocks = re.split(r"(?im)^\s*new\s+linecode\.", text)[1:]
    for block in blocks:
        # A block runs over its continuation lines (starting with '~').
        lines = block.splitlines()
        body = [lines[0]] + [ln.lstrip()[1:] for ln in lines[1:] if ln.lstrip().startswith("~")]
        joined = " ".join(body)
        name = joined.split()[0].lower()
        fields = {}
        for key in ("rmatrix", "xmatrix", "cmatrix"):
            m = re.search(key + r"\s*=\s*[\(\[]([^\)\]]*)[\)\]]", joined, flags=re.I)
            if m:
                fields[key] = _lower_triangle(m.group(1))
        codes[name] = LineCode(name, fields["rmatrix"], fields["xmatrix"], fields.get("cmatrix"))
    return codes


def line_z1_ohm(code: str, length_ft: float) -> complex:
    """Positive-sequence series impedance in ohms of ``length_ft`` of line code ``code``."""
    return parse_linecodes()[code].z1_ohm_per_mile * length_ft / FT_PER_MILE


def line_b1_us(code: str, length_ft: float, f_hz: float = 60.0) -> float:
    """Total positive-sequence shunt susceptance in microsiemens (B = 2 pi f C)."""
    c_nf = parse_linecodes()[code].c1_nf_per_mile * length_ft / FT_PER_MILE
    return 2.0 * np.pi * f_hz * c_nf * 1e-9 * 1e6
