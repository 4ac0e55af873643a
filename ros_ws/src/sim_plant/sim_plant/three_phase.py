"""Three-phase (phase-frame) model of the IEEE 13-node feeder and its power flow, read from the shipped DSS file.

Unlike the balanced positive-sequence plant (``network``/``powerflow``), every phase node is a separate
unknown: lines carry their full phase impedance and shunt capacitance matrices, laterals keep their phases
in the DSS node order (``632.3.2``), transformers and regulators are winding models, loads are per phase
and per connection. The element models follow OpenDSS so that the result can be checked against it
(``tests/unit/test_three_phase.py`` does, to 1e-4 p.u. and 0.05 degrees):

* Source: a Thevenin equivalent as OpenDSS's Vsource builds it (Z1 from MVAsc3, Z0 from MVAsc1, X1/R1 = 4,
  X0/R0 = 3, the OpenDSS defaults) behind ideal EMFs of pu * basekv at Angle, entered as a Norton equivalent,
  not a fixed voltage at bus 650 (the source and substation drops are kept).
* Line codes without a Cmatrix (mtx601..605) get OpenDSS's LineCode default C1 = 3.4, C0 = 1.6 nF per unit
  length, i.e. Cs = (2 C1 + C0)/3 = 2.8 and Cm = (C0 - C1)/3 = -0.6 nF/mi: OpenDSS reports exactly that
  matrix for them (``LineCodes.Cmatrix``), and dropping it moves the voltages by more than the tolerance.
* Lines are lumped pi sections (half the shunt admittance at each end); ``Switch=y`` makes OpenDSS set the
  length to 0.001 (no units), so the 671-692 switch is 1e-7 ohm per phase.
* Transformers: per phase a two-winding leakage admittance y = 1/(sum %r + j XHL) per unit on the winding
  kVA, scaled to siemens by the tapped winding voltages; OpenDSS's delta winding phase k sits between node k
  and node k-1 (so the 115 kV delta to 4.16 kV wye substation lags 30 degrees).
* Loads: OpenDSS's models 1 (constant PQ), 2 (constant Z) and 5 (constant current magnitude) with its
  voltage band: below Vminpu (default 0.95) the current follows a line from the Vminpu value down to the
  constant-impedance value at Vlowpu (0.50), above Vmaxpu (1.05) a constant impedance, below Vlowpu the
  nominal impedance. Delta phase k of a load sits between node k and node k+1 (Load.pas, CalcVTerminalPhase).

The power flow is a fixed-point iteration on the nodal admittance matrix (factored once) with the loads as
voltage-dependent current injections; it stops when the current mismatch, max |Y V - I_load(V)| in amperes,
is below the tolerance.
Islanded (``build_island_network``, ``solve_island``): the paper's microgrid as the balanced case builds it
(substation and regulators out, 671-684 made three-phase, the three generators as balanced EMFs behind their
impedance, the loads of a restoration stage), solved for sharing by rating and V1 = 1.0 p.u. at the PCC.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from sim_plant.feeder_dss import FT_PER_MILE, dss_text, parse_linecodes

SQRT3 = np.sqrt(3.0)
_UNIT_FT = {"mi": FT_PER_MILE, "kft": 1000.0, "ft": 1.0, "km": 3280.839895, "m": 3.280839895, "none": None}
_OPS = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.divide}


# ----------------------------------------------------------------------------------------------- parsing


@dataclass
class DssCommand:
    verb: str  # "new" or "edit"
    cls: str
    name: str
    props: list[tuple[str, str]]


def _strip_comments(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    out = []
    for ln in text.splitlines():
        ln = re.split(r"!|//", ln, maxsplit=1)[0]
        out.append(ln.rstrip())
    return "\n".join(out)


def _tokens(body: str) -> list[str]:
    """Split on blanks, keeping bracketed and quoted values whole."""
    toks, cur, depth, quote = [], "", 0, ""
    for ch in body:
        if quote:
            cur += ch
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote, cur = ch, cur + ch
        elif ch in "([{":
            depth, cur = depth + 1, cur + ch
        elif ch in ")]}":
            depth, cur = depth - 1, cur + ch
        elif ch.isspace() and depth == 0:
            if cur:
                toks.append(cur)
            cur = ""
        else:
            cur += ch
    if cur:
        toks.append(cur)
    # "key = value" written with blanks around '='
    merged: list[str] = []
    i = 0
    while i < len(toks):
        t = toks[i]
        if t == "=" and merged and i + 1 < len(toks):
            merged[-1] += "=" + toks[i + 1]
            i += 2
            continue
        if t.endswith("=") and i + 1 < len(toks):
            merged.append(t + toks[i + 1])
            i += 2
            continue
        if t.startswith("=") and merged:
            merged[-1] += t
            i += 1
            continue
        merged.append(t)
        i += 1
    return merged


def parse_commands(text: str) -> list[DssCommand]:
    """The ``New``/``Edit``/``Class.Name.prop=value`` commands of a DSS script, continuation lines joined."""
    logical: list[str] = []
    for ln in _strip_comments(text).splitlines():
        s = ln.strip()
        if not s:
            continue
        if s.startswith("~") or re.match(r"(?i)more\s", s):
            if logical:
                logical[-1] += " " + (s[1:] if s.startswith("~") else s[4:])
            continue
        logical.append(s)
    cmds: list[DssCommand] = []
    for s in logical:
        toks = _tokens(s)
        verb = toks[0].lower()
        if verb in ("new", "edit") and len(toks) > 1:
            obj, props = toks[1], toks[2:]
            if "=" in obj:  # "new object=Line.x"
                obj = obj.split("=", 1)[1]
        elif re.match(r"(?i)^(transformer|line|load|capacitor|vsource|linecode)\.[^=]+\.[^=.]+=", toks[0]):
            cls, name, rest = toks[0].split(".", 2)
            cmds.append(DssCommand("edit", cls.lower(), name.lower(), [_kv(rest)] + [_kv(t) for t in toks[1:]]))
            continue
        else:
            continue
        cls, _, name = obj.partition(".")
        cmds.append(DssCommand(verb, cls.lower(), name.lower(), [_kv(t) for t in props]))
    return cmds


def _kv(tok: str) -> tuple[str, str]:
    k, sep, v = tok.partition("=")
    return (k.lower(), v) if sep else ("", k)


def _num(v: str) -> float:
    v = v.strip()
    if v[:1] in "([{" and v[-1:] in ")]}":
        parts = v[1:-1].split()
        stack: list[float] = []
        for p in parts:
            if p in _OPS and len(stack) >= 2:
                b, a = stack.pop(), stack.pop()
                stack.append(float(_OPS[p](a, b)))
            else:
                stack.append(float(p))
        if len(stack) != 1:
            raise ValueError(f"cannot evaluate {v!r}")
        return stack[0]
    return float(v)


def _arr(v: str) -> list[str]:
    v = v.strip()
    if v[:1] in "([{\"'":
        v = v[1:-1]
    return v.replace(",", " ").split()


def _bus(spec: str, nconds: int, default_phases: int) -> tuple[str, list[int]]:
    """``'632.3.2'`` -> ('632', [3, 2]); bare names take nodes 1..phases, then ground (node 0)."""
    parts = spec.lower().split(".")
    nodes = [int(p) for p in parts[1:]]
    if not nodes:
        nodes = list(range(1, default_phases + 1))
    nodes += [0] * (nconds - len(nodes))
    return parts[0], nodes[:nconds]


# ---------------------------------------------------------------------------------------------- elements


@dataclass
class Branch:
    """A linear multi-terminal element: the admittance ``y_s`` between its conductors, in siemens."""

    name: str
    conductors: list[tuple[str, int]]  # (bus, node) per row of y_s; node 0 is ground
    y_s: np.ndarray


@dataclass
class Load:
    name: str
    bus: str
    nodes: list[int]
    conn: str  # "wye" or "delta"
    model: int
    s_va_phase: complex  # nominal per-phase power
    v_base_v: float  # nominal voltage across one phase of the load
    vminpu: float = 0.95
    vmaxpu: float = 1.05
    vlowpu: float = 0.50

    def phase_pairs(self) -> list[tuple[int, int]]:
        n = len(self.nodes) if self.conn == "delta" else len(self.nodes) - 1
        if self.conn == "wye":
            return [(self.nodes[k], self.nodes[-1]) for k in range(n)]
        if len(self.nodes) == 2:
            return [(self.nodes[0], self.nodes[1])]
        return [(self.nodes[k], self.nodes[(k + 1) % n]) for k in range(n)]

    def phase_current_a(self, v_v: complex, v_low_pu: float | None = None) -> complex:
        """Current drawn through one phase at voltage ``v_v`` across it (Load.pas DoConstant*Load).

        With ``v_low_pu``: the balanced case's load characteristic instead (the one the dynamic models use):
        constant PQ, I or Z at every voltage above ``v_low_pu``, constant impedance below it.
        """
        y_eq = np.conj(self.s_va_phase) / self.v_base_v**2
        if self.model == 2:
            return y_eq * v_v
        if v_low_pu is not None:
            e = {1: 0.0, 5: 1.0}.get(self.model)
            if e is None:
                raise ValueError(f"Load.{self.name}: model {self.model} is not supported (only 1, 2, 5)")
            v_pu = max(abs(v_v) / self.v_base_v, v_low_pu)
            return y_eq * v_v * v_pu ** (e - 2.0)
        vmag = abs(v_v)
        v_low, v_95, v_105 = (self.vlowpu * self.v_base_v, self.vminpu * self.v_base_v, self.vmaxpu * self.v_base_v)
        if self.model == 1:
            y_95, y_105 = y_eq / self.vminpu**2, y_eq / self.vmaxpu**2
        elif self.model == 5:
            y_95, y_105 = y_eq / self.vminpu, y_eq / self.vmaxpu
        else:
            raise ValueError(f"Load.{self.name}: model {self.model} is not supported (only 1, 2, 5)")
        if vmag <= v_low:
            return y_eq * v_v
        if vmag <= v_95:
            i_low, i_95 = y_eq * v_low, y_95 * v_95
            slope = (i_95 - i_low) / (v_95 - v_low)
            return (i_low + slope * (vmag - v_low)) / vmag * v_v
        if vmag > v_105:
            return y_105 * v_v
        if self.model == 1:
            return np.conj(self.s_va_phase / v_v)
        return np.conj(self.s_va_phase / (v_v / vmag * self.v_base_v))


@dataclass
class Source:
    name: str
    bus: str
    emf_v: np.ndarray  # line-to-neutral EMF per phase
    z_ohm: np.ndarray  # 3x3 Thevenin impedance


@dataclass
class Network:
    branches: list[Branch]
    loads: list[Load]
    source: Source
    voltage_bases_kv: list[float]
    nodes: list[tuple[str, int]] = field(default_factory=list)

    def node_index(self) -> dict[tuple[str, int], int]:
        return {n: i for i, n in enumerate(self.nodes)}


def _check_nodes(name: str, bus: str, nodes: list[int], nphases: int) -> None:
    if len(set(n for n in nodes[:nphases] if n)) != len([n for n in nodes[:nphases] if n]):
        raise ValueError(f"{name}: bus {bus} names a node twice: {nodes}")


def _line(cmd: DssCommand, codes: dict, known_phases: dict[str, set[int]], f_hz: float) -> Branch:
    name = f"Line.{cmd.name}"
    p = {k: v for k, v in cmd.props}
    nph = int(_num(p.get("phases", "3")))
    switch = p.get("switch", "n").lower()[:1] in ("y", "t")
    length = 0.001 if switch else 1.0
    units_ft: float | None = None
    # OpenDSS's Line defaults (queried): ordinary lines, and Switch=y (which also sets length 0.001, no units).
    seq = dict(r1=1.0, x1=1.0, r0=1.0, x0=1.0, c1=1.1, c0=1.0) if switch else \
        dict(r1=0.058, x1=0.1206, r0=0.1784, x0=0.4047, c1=3.4, c0=1.6)
    code = None
    for k, v in cmd.props:
        if k == "linecode":
            code = v.lower()
            if code not in codes:
                raise ValueError(f"{name}: linecode {code} is not defined")
        elif k == "length":
            length = _num(v)
        elif k == "units":
            if v.lower() not in _UNIT_FT:
                raise ValueError(f"{name}: unknown length unit {v!r}")
            units_ft = _UNIT_FT[v.lower()]
        elif k in seq:
            seq[k] = _num(v)
    if code is not None:
        lc = codes[code]
        if lc.r_ohm_per_mile.shape[0] != nph:
            raise ValueError(f"{name}: linecode {code} has {lc.r_ohm_per_mile.shape[0]} phases, the line {nph}")
        z_ohm_per = (lc.r_ohm_per_mile + 1j * lc.x_ohm_per_mile) / FT_PER_MILE
        c_nf = lc.c_nf_per_mile if lc.c_nf_per_mile is not None else _default_cmatrix_nf(nph)
        yc_per = 1j * 2 * np.pi * f_hz * c_nf * 1e-9 / FT_PER_MILE
        # in ft; a length without units is in the line code's unit (mi)
        scale = length * (FT_PER_MILE if units_ft is None else units_ft)
    else:
        z1, z0 = complex(seq["r1"], seq["x1"]), complex(seq["r0"], seq["x0"])
        z_ohm_per = _seq_to_phase(z1, z0, nph)
        yc_per = 1j * 2 * np.pi * f_hz * _seq_to_phase(seq["c1"], seq["c0"], nph).real * 1e-9
        scale = length  # the sequence values are per unit of the line's own length unit
    z_ohm = z_ohm_per * scale
    yc_s = yc_per * scale
    try:
        cond = np.linalg.cond(z_ohm)
        if not np.isfinite(cond) or cond > 1e12:
            raise np.linalg.LinAlgError
        y_series = np.linalg.inv(z_ohm)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name}: the series impedance matrix is singular") from None
    b1, n1 = _bus(p.get("bus1", ""), nph, nph)
    b2, n2 = _bus(p.get("bus2", ""), nph, nph)
    for b, nodes in ((b1, n1), (b2, n2)):
        _check_nodes(name, b, nodes, nph)
        have = known_phases.get(b)
        if have is not None:
            missing = [n for n in nodes if n and n not in have]
            if missing:
                raise ValueError(f"{name}: bus {b} has no phase {missing[0]} (it has {sorted(have)})")
    y = np.zeros((2 * nph, 2 * nph), complex)
    y[:nph, :nph] = y_series + yc_s / 2
    y[nph:, nph:] = y_series + yc_s / 2
    y[:nph, nph:] = -y_series
    y[nph:, :nph] = -y_series
    return Branch(name, [(b1, n) for n in n1] + [(b2, n) for n in n2], y)


def _seq_to_phase(x1, x0, nph: int) -> np.ndarray:
    if nph == 1:  # OpenDSS: a one-phase line from sequence data takes the positive-sequence value
        return np.array([[x1]], dtype=complex)
    s, m = (2 * x1 + x0) / 3, (x0 - x1) / 3
    return np.full((nph, nph), m, dtype=complex) + np.eye(nph) * (s - m)


def _default_cmatrix_nf(nph: int) -> np.ndarray:
    # OpenDSS LineCode defaults C1 = 3.4, C0 = 1.6 nF per unit length stay in force when only R/X matrices
    # are given (queried: LineCodes.Cmatrix of mtx601 is 2.8 on, -0.6 off the diagonal, nF/mi).
    # A one-phase code takes Cs = (2 C1 + C0)/3 too (OpenDSS reports 2.8 for mtx605).
    c1, c0 = 3.4, 1.6
    cs, cm = (2 * c1 + c0) / 3, (c0 - c1) / 3
    return np.full((nph, nph), cm) + np.eye(nph) * (cs - cm) if nph > 1 else np.array([[cs]])


def _transformer(name: str, props: list[tuple[str, str]]) -> Branch:
    nph, nw = 3, 2
    wdg = [dict(bus="", conn="wye", kv=12.47, kva=1000.0, r_pct=0.2, tap=1.0) for _ in range(3)]
    xhl_pct = 7.0
    active = 0
    for k, v in props:
        if k == "phases":
            nph = int(_num(v))
        elif k == "windings":
            nw = int(_num(v))
        elif k == "wdg":
            active = int(_num(v)) - 1
        elif k == "bus":
            wdg[active]["bus"] = v
        elif k == "conn":
            wdg[active]["conn"] = "delta" if v.lower().startswith(("d", "l")) else "wye"
        elif k == "kv":
            wdg[active]["kv"] = _num(v)
        elif k == "kva":
            wdg[active]["kva"] = _num(v)
        elif k == "%r":
            wdg[active]["r_pct"] = _num(v)
        elif k == "tap":
            wdg[active]["tap"] = _num(v)
        elif k in ("buses", "conns", "kvs", "kvas", "taps", "%rs"):
            key = {"buses": "bus", "conns": "conn", "kvs": "kv", "kvas": "kva", "taps": "tap", "%rs": "r_pct"}[k]
            for i, item in enumerate(_arr(v)):
                if key == "bus":
                    wdg[i][key] = item
                elif key == "conn":
                    wdg[i][key] = "delta" if item.lower().startswith(("d", "l")) else "wye"
                else:
                    wdg[i][key] = _num(item)
        elif k == "xhl":
            xhl_pct = _num(v)
        elif k == "%loadloss":
            for w in wdg:
                w["r_pct"] = _num(v) / 2
    if nw != 2:
        raise ValueError(f"{name}: only two-winding transformers are supported")
    s_va_phase = wdg[0]["kva"] * 1e3 / nph
    z_pu = (wdg[0]["r_pct"] + wdg[1]["r_pct"]) / 100 + 1j * xhl_pct / 100
    y_pu = 1 / z_pu
    v_wdg = []
    conductors: list[tuple[str, int]] = []
    incid_rows = []  # winding-voltage incidence, one row per (winding, phase)
    for w in wdg[:2]:
        kv_phase = w["kv"] / SQRT3 if (w["conn"] == "wye" and nph > 1) else w["kv"]
        v_wdg.append(kv_phase * 1e3 * w["tap"])
    base = 0
    for wi, w in enumerate(wdg[:2]):
        bus, nodes = _bus(w["bus"], nph + 1, nph)
        conductors += [(bus, n) for n in nodes]
        for k in range(nph):
            row = np.zeros(2 * (nph + 1))
            if w["conn"] == "wye":
                row[base + k], row[base + nph] = 1.0, -1.0
            elif nph == 1:
                row[base], row[base + 1] = 1.0, -1.0
            else:
                row[base + k], row[base + (k - 1) % nph] = 1.0, -1.0
            incid_rows.append((wi, k, row))
        base += nph + 1
    y = np.zeros((2 * (nph + 1),) * 2, complex)
    for w1, k1, r1 in incid_rows:
        for w2, k2, r2 in incid_rows:
            if k1 != k2:
                continue
            sign = 1.0 if w1 == w2 else -1.0
            y += sign * y_pu * s_va_phase / (v_wdg[w1] * v_wdg[w2]) * np.outer(r1, r2)
    return Branch(name, conductors, y)


def _capacitor(cmd: DssCommand) -> Branch:
    p = {k: v for k, v in cmd.props}
    nph = int(_num(p.get("phases", "3")))
    kvar, kv = _num(p.get("kvar", "1200")), _num(p.get("kv", "12.47"))
    if p.get("conn", "wye").lower().startswith(("d", "l")):
        raise ValueError(f"Capacitor.{cmd.name}: delta capacitors are not supported")
    # Rated kvar at rated kV: kV is line-to-line for a multi-phase (wye) bank, across the unit for one phase.
    v_phase_v = kv * 1e3 / SQRT3 if nph > 1 else kv * 1e3
    b_phase = kvar * 1e3 / nph / v_phase_v**2
    bus, nodes = _bus(p.get("bus1", ""), nph, nph)
    y = np.zeros((2 * nph, 2 * nph), complex)
    ys = 1j * b_phase * np.eye(nph)
    y[:nph, :nph], y[nph:, nph:], y[:nph, nph:], y[nph:, :nph] = ys, ys, -ys, -ys
    return Branch(f"Capacitor.{cmd.name}", [(bus, n) for n in nodes] + [(bus, 0)] * nph, y)


def _load(cmd: DssCommand) -> Load:
    p = {k: v for k, v in cmd.props}
    nph = int(_num(p.get("phases", "3")))
    conn = "delta" if p.get("conn", "wye").lower().startswith(("d", "l")) else "wye"
    kv, kw = _num(p.get("kv", "12.47")), _num(p.get("kw", "10"))
    kvar = _num(p["kvar"]) if "kvar" in p else kw * np.tan(np.arccos(_num(p.get("pf", "0.88"))))
    nconds = nph + 1 if conn == "wye" else (2 if nph == 1 else nph)
    bus, nodes = _bus(p.get("bus1", ""), nconds, nph)
    v_base = kv * 1e3 / SQRT3 if (conn == "wye" and nph > 1) else kv * 1e3
    return Load(cmd.name, bus, nodes, conn, int(_num(p.get("model", "1"))), complex(kw, kvar) * 1e3 / nph, v_base,
                _num(p.get("vminpu", "0.95")), _num(p.get("vmaxpu", "1.05")), _num(p.get("vlowpu", "0.50")))


def _source(cmd: DssCommand) -> Source:
    p = {k: v for k, v in cmd.props}
    kv, pu, ang = _num(p.get("basekv", "115")), _num(p.get("pu", "1.0")), _num(p.get("angle", "0"))
    mvasc3, mvasc1 = _num(p.get("mvasc3", "2000")), _num(p.get("mvasc1", "2100"))
    x1r1, x0r0 = _num(p.get("x1r1", "4")), _num(p.get("x0r0", "3"))
    # Vsource.pas: |Z1| from MVAsc3; Z0 at angle atan(X0/R0) so that |2 Z1 + Z0| = 3 kV^2 / MVAsc1.
    r1 = kv**2 / mvasc3 / np.sqrt(1 + x1r1**2)
    x1 = r1 * x1r1
    a, b = 1 + x0r0**2, 4 * (r1 + x1 * x0r0)
    c = 4 * (r1**2 + x1**2) - (3 * kv**2 / mvasc1) ** 2
    r0 = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    z1, z0 = complex(r1, x1), complex(r0, r0 * x0r0)
    emf = pu * kv * 1e3 / SQRT3 * np.exp(1j * np.deg2rad(ang - 120 * np.arange(3)))
    bus, _ = _bus(p.get("bus1", "sourcebus"), 3, 3)
    return Source(f"Vsource.{cmd.name}", bus, emf, _seq_to_phase(z1, z0, 3))


def alternate_tap_commands(text: str) -> list[DssCommand]:
    """The fixed-tap commands of the file's commented-out "Alternate Solution Script"."""
    found = re.findall(r"(?im)^\s*(transformer\.\w+\.taps\s*=\s*\[[^\]]*\])", text)
    return parse_commands("\n".join(found))


def build_network(text: str | None = None, *, fixed_taps: bool = True) -> Network:
    """The three-phase network of a DSS script (default: the shipped IEEE 13-node file).

    ``fixed_taps`` applies the regulator taps of the file's "Alternate Solution Script" (controls off).
    """
    text = dss_text() if text is None else text
    cmds = parse_commands(text)
    if fixed_taps:
        cmds += alternate_tap_commands(text)
    codes = parse_linecodes(text)
    for c in cmds:
        units = {k: v for k, v in c.props}.get("units", "mi").lower()
        if c.cls == "linecode" and units != "mi":
            # feeder_dss.parse_linecodes reads every matrix as per mile
            raise ValueError(f"LineCode.{c.name}: units={units} is not supported (only mi)")
    f_hz = 60.0
    source = None
    objs: dict[tuple[str, str], DssCommand] = {}
    order: list[tuple[str, str]] = []
    for c in cmds:
        key = (c.cls, c.name)
        if c.verb == "new" or key not in objs:
            objs[key] = DssCommand(c.verb, c.cls, c.name, list(c.props))
            order.append(key)
        else:
            objs[key].props += c.props
    bases: list[float] = []
    m = re.search(r"(?im)^\s*set\s+voltagebases\s*=\s*([\[\(][^\]\)]*[\]\)])", _strip_comments(text))
    if m:
        bases = [float(v) for v in _arr(m.group(1))]
    branches: list[Branch] = []
    loads: list[Load] = []
    line_cmds = []
    for key in order:
        c = objs[key]
        if c.cls == "circuit":
            source = _source(c)
        elif c.cls == "transformer":
            branches.append(_transformer(f"Transformer.{c.name}", c.props))
        elif c.cls == "capacitor":
            branches.append(_capacitor(c))
        elif c.cls == "load":
            loads.append(_load(c))
        elif c.cls == "line":
            line_cmds.append(c)
    if source is None:
        raise ValueError("no circuit (Vsource) defined")
    # Phases a bus has: from its multi-phase (three-phase) connections; laterals must use a subset.
    known: dict[str, set[int]] = {source.bus: {1, 2, 3}}
    for br in branches:
        for b, n in br.conductors:
            if n:
                known.setdefault(b, set()).add(n)
    for c in line_cmds:
        p = {k: v for k, v in c.props}
        nph = int(_num(p.get("phases", "3")))
        for side in ("bus1", "bus2"):
            b, nodes = _bus(p.get(side, ""), nph, nph)
            if len([x for x in nodes if x]) == 3:
                known.setdefault(b, set()).update(nodes)
    # A bus reached only by laterals defines its phases by the first lateral that names it.
    for c in line_cmds:
        p = {k: v for k, v in c.props}
        nph = int(_num(p.get("phases", "3")))
        for side in ("bus1", "bus2"):
            b, nodes = _bus(p.get(side, ""), nph, nph)
            known.setdefault(b, set(n for n in nodes if n))
    line_buses = {b for c in line_cmds for side in ("bus1", "bus2")
                  for b in [_bus({k: v for k, v in c.props}.get(side, ""), 1, 1)[0]]}
    for br in branches:  # a capacitor names its phases itself: check them against the lines at its bus
        if br.name.startswith("Capacitor.") and br.conductors[0][0] in line_buses:
            bus = br.conductors[0][0]
            have = set()
            for c in line_cmds:
                p = {k: v for k, v in c.props}
                nph = int(_num(p.get("phases", "3")))
                for side in ("bus1", "bus2"):
                    b, nodes = _bus(p.get(side, ""), nph, nph)
                    if b == bus:
                        have |= {n for n in nodes if n}
            missing = [n for b, n in br.conductors if n and n not in have]
            if missing:
                raise ValueError(f"{br.name}: bus {bus} has no phase {missing[0]} (its lines have {sorted(have)})")
    for c in line_cmds:
        branches.append(_line(c, codes, known, f_hz))
    for ld in loads:
        have = known.get(ld.bus, set())
        missing = [n for n in ld.nodes if n and n not in have]
        if missing:
            raise ValueError(f"Load.{ld.name}: bus {ld.bus} has no phase {missing[0]} (it has {sorted(have)})")
    nodes = sorted({(b, n) for br in branches for b, n in br.conductors if n} | {(source.bus, k) for k in (1, 2, 3)})
    return Network(branches, loads, source, bases, nodes)


# -------------------------------------------------------------------------------------------- power flow


@dataclass
class PowerFlowResult:
    nodes: list[tuple[str, int]]
    v_v: np.ndarray  # complex node voltages to ground, volts
    v_base_v: dict[str, float]  # line-to-neutral base per bus
    iterations: int
    mismatch_a: float
    losses_va: complex
    element_power_va: dict[str, list[complex]]  # power into each terminal, summed over its conductors
    element_losses_va: dict[str, complex]
    load_power_va: dict[str, complex]  # power drawn by each load at the solved voltages

    def v_pu(self) -> dict[str, complex]:
        """Per-unit complex voltage of every phase node, keyed ``'bus.node'``."""
        return {f"{b}.{n}": v / self.v_base_v[b] for (b, n), v in zip(self.nodes, self.v_v, strict=True)}


def _y_matrix(net: Network, idx: dict) -> np.ndarray:
    n = len(net.nodes)
    y = np.zeros((n, n), complex)
    for br in net.branches:
        rows = [idx[c] if c[1] else -1 for c in br.conductors]
        for i, ri in enumerate(rows):
            if ri < 0:
                continue
            for j, rj in enumerate(rows):
                if rj >= 0:
                    y[ri, rj] += br.y_s[i, j]
    return y


def _load_injections(net: Network, idx: dict, n: int, v_low_pu: float | None = None):
    """The loads' node pairs (-1: ground) and the map v (node voltages, V) -> their current injections (A)
    (``v_low_pu``: see ``Load.phase_current_a``)."""
    pairs = [[(idx[(ld.bus, a)] if a else -1, idx[(ld.bus, b)] if b else -1) for a, b in ld.phase_pairs()]
             for ld in net.loads]

    def load_inj(v: np.ndarray) -> np.ndarray:
        inj = np.zeros(n, complex)
        vg = np.append(v, 0.0)  # index -1 is ground
        for ld, pp in zip(net.loads, pairs, strict=True):
            for a, b in pp:
                cur = ld.phase_current_a(vg[a] - vg[b], v_low_pu)
                if a >= 0:
                    inj[a] -= cur
                if b >= 0:
                    inj[b] += cur
        return inj

    return pairs, load_inj


def solve(net: Network | None = None, *, tol_a: float = 1e-10, max_iter: int = 200) -> PowerFlowResult:
    """Three-phase power flow ``Y V = I_source + I_load(V)``: fixed point, the LU of Y computed once."""
    net = build_network() if net is None else net
    idx = net.node_index()
    n = len(net.nodes)
    y = _y_matrix(net, idx)
    # The source impedance as a Norton equivalent: its admittance in Y, its EMF as a fixed injection.
    src_rows = [idx[(net.source.bus, k)] for k in (1, 2, 3)]
    y_src = np.linalg.inv(net.source.z_ohm)
    y[np.ix_(src_rows, src_rows)] += y_src
    i_src = np.zeros(n, complex)
    i_src[src_rows] = y_src @ net.source.emf_v
    lu = sla.lu_factor(y)
    pairs, load_inj = _load_injections(net, idx, n)

    v = sla.lu_solve(lu, i_src)
    inj = load_inj(v)
    mismatch = np.inf
    it = 0
    while mismatch >= tol_a:
        if it == max_iter:
            raise RuntimeError(f"three-phase power flow did not converge: mismatch {mismatch:.3g} A after {it}")
        it += 1
        v = sla.lu_solve(lu, i_src + inj)
        new_inj = load_inj(v)
        # Y V = I_src + inj(V_old) holds to rounding, so the mismatch is the change of the load currents.
        mismatch = float(np.max(np.abs(new_inj - inj)))
        inj = new_inj
    v_base = _bus_bases(net, i_src, lu)
    el_p: dict[str, list[complex]] = {}
    el_loss: dict[str, complex] = {}
    vg = np.append(v, 0.0)
    for br in net.branches:
        rows = [idx[c] if c[1] else -1 for c in br.conductors]
        vt = vg[rows]
        s = vt * np.conj(br.y_s @ vt)
        nt = 2
        per = len(rows) // nt
        el_p[br.name] = [complex(s[k * per:(k + 1) * per].sum()) for k in range(nt)]
        el_loss[br.name] = complex(s.sum())
    load_p = {f"Load.{ld.name}": complex(sum((vg[a] - vg[b]) * np.conj(ld.phase_current_a(vg[a] - vg[b]))
                                             for a, b in pp)) for ld, pp in zip(net.loads, pairs, strict=True)}
    # OpenDSS's Circuit.Losses leaves out capacitors (their "loss" is the reactive power they supply).
    losses = sum((s for k, s in el_loss.items() if not k.startswith("Capacitor.")), 0j)
    return PowerFlowResult(list(net.nodes), v, v_base, it, mismatch, losses, el_p, el_loss, load_p)


def _bus_bases(net: Network, i_src: np.ndarray, lu) -> dict[str, float]:
    """Line-to-neutral base voltage per bus: the nearest of ``Set Voltagebases`` to its no-load voltage."""
    v0 = sla.lu_solve(lu, i_src)
    bases_v = np.array(net.voltage_bases_kv or [np.abs(net.source.emf_v).max() * SQRT3 / 1e3]) * 1e3 / SQRT3
    out: dict[str, float] = {}
    for (b, _), v in zip(net.nodes, v0, strict=True):
        if b in out:
            continue
        out[b] = float(bases_v[np.argmin(np.abs(bases_v - abs(v)))])
    return out


# ---------------------------------------------------------------------------------------------- islanded

A_OP = np.exp(2j * np.pi / 3)  # the operator a: positive sequence a-b-c lags 0, 120, 240 degrees
_SEQ = np.array([[1, 1, 1], [1, A_OP, A_OP**2], [1, A_OP**2, A_OP]]) / 3  # (v0, v1, v2) = _SEQ @ (va, vb, vc)


def sequence_components(v_abc) -> np.ndarray:
    """Symmetrical components (zero, positive, negative) of a phase a-b-c vector (amplitude-invariant)."""
    return _SEQ @ np.asarray(v_abc, dtype=complex)


@dataclass
class IslandGenerator:
    """A generator as a balanced (positive-sequence) EMF behind a per-phase impedance, solidly grounded wye."""

    name: str
    label: str
    bus: str
    s_kva: float
    z_ohm: complex  # the same in every sequence: z1 = z2 = z0


@dataclass
class IslandNetwork:
    branches: list[Branch]
    loads: list[Load]
    generators: list[IslandGenerator]
    voltage_bases_kv: list[float]
    nodes: list[tuple[str, int]] = field(default_factory=list)
    dss_loads_by_case_load: dict[str, list[str]] = field(default_factory=dict)

    def node_index(self) -> dict[tuple[str, int], int]:
        return {n: i for i, n in enumerate(self.nodes)}


def _case_load_of(dss_name: str, case_names: set[str]) -> str:
    """The balanced case's load a DSS load belongs to: the same name, or the name without its phase letter
    (634a/b/c are the case's 634, lumped)."""
    if dss_name in case_names:
        return dss_name
    if dss_name[-1:] in "abc" and dss_name[:-1] in case_names:
        return dss_name[:-1]
    raise ValueError(f"Load.{dss_name}: no load of the balanced case corresponds to it")


def _three_phase_line_from_two(code, length_ft: float, f_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Series impedance and shunt admittance (ohm, S) of a two-phase code "made three-phase" (671-684).

    Consistent with the balanced case (feeder_dss: Z1 = mean(self) - mean(mutual) of the 2x2 matrix): a
    transposed three-phase line with self Zs = mean of the 2x2 diagonal and mutual Zm = its off-diagonal, so
    that Zs - Zm is exactly the balanced case's Z1; the code has no Cmatrix, so OpenDSS's default C applies.
    """
    z2 = (code.r_ohm_per_mile + 1j * code.x_ohm_per_mile) / FT_PER_MILE * length_ft
    zs, zm = np.trace(z2) / 2, z2[0, 1]
    z3 = np.full((3, 3), zm) + np.eye(3) * (zs - zm)
    yc = 1j * 2 * np.pi * f_hz * _default_cmatrix_nf(3) * 1e-9 / FT_PER_MILE * length_ft
    return z3, yc


def generator_impedance_ohm(gen, v_kv: float) -> complex:
    """Per-phase impedance of a generator: ra + j (x'd + x'q)/2 on its own rating, in ohms.

    (x''d + x''q)/2 is the usual negative-sequence reactance of a synchronous machine; the case's two-axis
    model has no subtransient reactances, so the transient ones stand in. The case has no zero-sequence data:
    the machine is taken as solidly grounded with z0 = z2 (an assumption). The positive-sequence value does not
    change the power flow (the EMF is solved for), only the negative- and zero-sequence currents it draws.
    """
    m = gen.machine
    z_base_ohm = v_kv**2 * 1e3 / gen.s_kva
    return complex(m.ra_pu, (m.xd1_pu + m.xq1_pu) / 2) * z_base_ohm


def build_island_network(case=None, served=("671", "675"), text: str | None = None, *,
                         add_case_loads: bool = False, switch_r_ohm: float | None = None) -> IslandNetwork:
    """The islanded three-phase microgrid of the paper, with the switchable loads ``served`` on.

    As the balanced case (``cases/ieee13_microgrid.yaml``): the substation is open, so there is no source and
    no substation transformer; the regulators are out too (the balanced case has line 650-632 start at 650,
    "substation regulator out"), so RG60 is bus 650 and line 650632 starts there. Line 671-684 is made
    three-phase (``_three_phase_line_from_two``). The three generators sit at their buses as balanced EMFs
    (``generator_impedance_ohm``). Loads: the DSS file's loads, by phase and connection, that belong to the
    case's loads served at this stage (fixed loads always, ``served`` of the switchable ones); the
    capacitors as in the DSS file (Cap2 at 611.3 where the balanced case lumps it at 684).

    ``add_case_loads``: a served load of the case with no load in the DSS file (the paper's heavy load at 671)
    becomes a balanced three-phase wye load of the case's P, Q and model at its bus (else it is refused).
    ``switch_r_ohm``: the 671-692 switch as that resistance per phase instead of OpenDSS's 1e-7 ohm (the
    dynamic model takes the balanced case's, see ``three_phase_model``).
    """
    from sim_plant.case import load_case
    from sim_plant.powerflow import topology_with

    case = load_case() if case is None else case
    topo = topology_with(case, list(served))
    grid = build_network(text)
    codes = parse_linecodes(text if text is not None else dss_text())
    case_names = {ld.name for ld in case.loads}
    by_case: dict[str, list[str]] = {}
    for ld in grid.loads:
        by_case.setdefault(_case_load_of(ld.name, case_names), []).append(ld.name)
    loads = [ld for ld in grid.loads if topo.loads_on[_case_load_of(ld.name, case_names)]]
    v_kv_case = {b.name: b.v_kv for b in case.buses}
    for name, on in topo.loads_on.items():
        if on and name not in by_case:
            if not add_case_loads:
                raise ValueError(f"load {name!r} of the balanced case has no load in the DSS file")
            cl = next(ld for ld in case.loads if ld.name == name)
            loads.append(Load(name, cl.bus, [1, 2, 3, 0], "wye", cl.model, complex(cl.p_kw, cl.q_kvar) * 1e3 / 3,
                              v_kv_case[cl.bus] * 1e3 / SQRT3))
            by_case[name] = [name]
    branches: list[Branch] = []
    for br in grid.branches:
        # Substation open; the regulators out as in the balanced case, whose 650-632 starts at 650 (RG60 = 650,
        # taps 1): with the substation open they would regulate nothing, the MGC holds the PCC voltage.
        if br.name.lower() in ("transformer.sub", "transformer.reg1", "transformer.reg2", "transformer.reg3"):
            continue
        conds = [("650" if b == "rg60" else b, n) for b, n in br.conductors]
        if switch_r_ohm is not None and br.name.lower() == "line.671692":
            ys = np.eye(3) / switch_r_ohm
            branches.append(Branch(br.name, conds, np.block([[ys, -ys], [-ys, ys]])))
            continue
        if br.name.lower() == "line.671684":
            line = next(ln for ln in case.lines if {ln.from_bus, ln.to_bus} == {"671", "684"})
            if line.code not in codes:
                raise ValueError(f"{br.name}: linecode {line.code} (of the case's line {line.name}) is not defined")
            z3, yc = _three_phase_line_from_two(codes[line.code], line.length_ft, case.f_hz)
            ys = np.linalg.inv(z3)
            y = np.block([[ys + yc / 2, -ys], [-ys, ys + yc / 2]])
            conds = [("671", k) for k in (1, 2, 3)] + [("684", k) for k in (1, 2, 3)]
            branches.append(Branch(br.name, conds, y))
            continue
        branches.append(Branch(br.name, conds, br.y_s))
    v_kv = {b.name: b.v_kv for b in case.buses}
    gens = [IslandGenerator(g.name, g.label, g.bus, g.s_kva, generator_impedance_ohm(g, v_kv[g.bus]))
            for g in case.generators]
    nodes = sorted({(b, n) for br in branches for b, n in br.conductors if n})
    have = set(nodes)
    for g in gens:
        for k in (1, 2, 3):
            if (g.bus, k) not in have:
                raise ValueError(f"generator {g.name}: bus {g.bus} has no phase {k}")
    return IslandNetwork(branches, loads, gens, grid.voltage_bases_kv, nodes, by_case)


def _nearest_bases(net: IslandNetwork, v_noload: np.ndarray) -> dict[str, float]:
    """Bus bases (line-to-neutral, V): the nearest of Set Voltagebases to each bus's no-load voltage."""
    bases_v = np.array(net.voltage_bases_kv) * 1e3 / SQRT3
    v_base: dict[str, float] = {}
    for (b, _), v in zip(net.nodes, v_noload, strict=True):
        v_base.setdefault(b, float(bases_v[np.argmin(np.abs(bases_v - abs(v)))]))
    return v_base


def island_bus_bases_v(net: IslandNetwork, case) -> dict[str, float]:
    """The bases ``solve_island`` uses: no-load voltages with 1 p.u. balanced EMFs behind the generators."""
    idx = net.node_index()
    y = _y_matrix(net, idx)
    inj = np.zeros(len(net.nodes), complex)
    v_kv = {b.name: b.v_kv for b in case.buses}
    rot = np.array([1, A_OP**2, A_OP])
    for g in net.generators:
        rows = [idx[(g.bus, k)] for k in (1, 2, 3)]
        y[rows, rows] += 1 / g.z_ohm
        inj[rows] += v_kv[g.bus] * 1e3 / SQRT3 * rot / g.z_ohm
    return _nearest_bases(net, np.linalg.solve(y, inj))


@dataclass
class IslandResult:
    case_name: str
    served: list[str]
    nodes: list[tuple[str, int]]
    v_v: np.ndarray
    v_base_v: dict[str, float]
    generators: list[IslandGenerator]
    s_gen_va: np.ndarray  # terminal power of each generator (all sequences), VA
    emf_v: np.ndarray  # positive-sequence EMF (phase a) of each generator, volts
    outer_iterations: int
    residual: float  # max of the sharing and PCC conditions (p.u.)
    mismatch_a: float  # current mismatch of the last nodal solve
    load_power_va: dict[str, complex]
    element_losses_va: dict[str, complex]  # power into each element (capacitors: their -jQ)

    def phases_pu(self, bus: str) -> dict[int, complex]:
        base = self.v_base_v[bus]
        return {n: v / base for (b, n), v in zip(self.nodes, self.v_v, strict=True) if b == bus}

    def sequences_pu(self, bus: str) -> np.ndarray:
        """(V0, V1, V2) in p.u. of a three-phase bus."""
        ph = self.phases_pu(bus)
        if set(ph) != {1, 2, 3}:
            raise ValueError(f"bus {bus} is not three-phase (phases {sorted(ph)})")
        return sequence_components([ph[1], ph[2], ph[3]])

    def vuf_pct(self, bus: str) -> float:
        _, v1, v2 = self.sequences_pu(bus)
        return float(abs(v2) / abs(v1) * 100)

    @property
    def losses_va(self) -> complex:
        return sum((s for k, s in self.element_losses_va.items() if not k.startswith("Capacitor.")), 0j)

    @property
    def capacitors_va(self) -> complex:
        return sum((s for k, s in self.element_losses_va.items() if k.startswith("Capacitor.")), 0j)

    def sharing_error(self) -> tuple[float, float]:
        """max over generators of |(P_i / P_total) / (S_i / S_total) - 1|, and the same for Q."""
        s_kva = np.array([g.s_kva for g in self.generators])
        w = s_kva / s_kva.sum()
        p, q = self.s_gen_va.real, self.s_gen_va.imag
        return float(np.max(np.abs(p / p.sum() / w - 1))), float(np.max(np.abs(q / q.sum() / w - 1)))


def solve_island(case=None, served=("671", "675"), *, text: str | None = None, tol_a: float = 1e-5,
                 tol: float = 1e-8, pcc_bus: str | None = None, load_v_low_pu: float | None = None,
                 add_case_loads: bool = False, switch_r_ohm: float | None = None) -> IslandResult:
    """Islanded three-phase power flow: the generators share P and Q by rating, the PCC's positive-sequence
    voltage is 1.0 p.u. at 0 degrees (the balanced case's reference and its dispatch, paper §6.1).

    Each generator is a balanced EMF E_i at angle theta_i behind its impedance (Norton: its admittance in Y,
    y E as an injection), so the phase-frame network stays linear apart from the loads and the LU of Y is
    computed once. Unknowns: (|E_i|, theta_i) of the three generators, with the PCC's positive-sequence angle
    the reference. Conditions (six): P_1/S_1 = P_2/S_2 = P_3/S_3 and the same for Q (terminal powers, all
    sequences), and V1_PCC = 1 + j0. ``scipy.optimize.root`` (hybr) solves them around the nodal solve
    (the fixed point of ``solve``), warm-started from the balanced power flow's EMFs. A balanced EMF, not a
    balanced terminal voltage: a machine's negative-sequence impedance is finite, so the terminal voltage of a
    generator feeding unbalanced loads is itself unbalanced.

    Tolerances: without the stiff source, the switch's 1e7 S against the generators' ~0.3 S leaves a rounding
    floor of ~1e-6 A in the nodal currents (|Y| |V| eps), i.e. ~1e-9 relative in the voltages; hence ``tol_a``
    1e-5 A for the nodal solve, ``tol`` 1e-8 for the sharing ratios and the PCC voltage (p.u.), and a finite-
    difference step of 1e-5 relative (``eps`` = 1e-10, its square) in the outer solve, well above that noise.

    ``load_v_low_pu``, ``add_case_loads``, ``switch_r_ohm``: the variant the dynamic model starts from (the
    balanced case's load characteristic, see ``Load.phase_current_a``; ``build_island_network``).
    """
    import scipy.optimize as so

    from sim_plant.case import load_case
    from sim_plant.powerflow import solve_power_flow, topology_with

    case = load_case() if case is None else case
    pcc = case.pcc_bus if pcc_bus is None else pcc_bus
    served = list(served)
    net = build_island_network(case, served, text, add_case_loads=add_case_loads, switch_r_ohm=switch_r_ohm)
    idx = net.node_index()
    n = len(net.nodes)
    y = _y_matrix(net, idx)
    gen_rows = [[idx[(g.bus, k)] for k in (1, 2, 3)] for g in net.generators]
    y_gen = [1 / g.z_ohm for g in net.generators]
    for rows, yg in zip(gen_rows, y_gen, strict=True):
        y[rows, rows] += yg
    lu = sla.lu_factor(y)
    v_kv = {b.name: b.v_kv for b in case.buses}
    v_ln_gen = np.array([v_kv[g.bus] * 1e3 / SQRT3 for g in net.generators])
    rot = np.array([1, A_OP**2, A_OP])  # phases a, b, c of a positive-sequence set

    def i_source(x: np.ndarray) -> np.ndarray:
        inj = np.zeros(n, complex)
        for k, (rows, yg) in enumerate(zip(gen_rows, y_gen, strict=True)):
            inj[rows] += yg * x[2 * k] * v_ln_gen[k] * np.exp(1j * x[2 * k + 1]) * rot
        return inj

    v_noload = sla.lu_solve(lu, i_source(np.tile([1.0, 0.0], len(net.generators))))
    v_base = _nearest_bases(net, v_noload)
    pairs, load_inj = _load_injections(net, idx, n, load_v_low_pu)

    state = {"v": v_noload, "mismatch": np.inf}

    def nodal(x: np.ndarray) -> np.ndarray:
        i_src = i_source(x)
        v = state["v"]
        inj = load_inj(v)
        for _ in range(500):
            v = sla.lu_solve(lu, i_src + inj)
            new_inj = load_inj(v)
            mismatch = float(np.max(np.abs(new_inj - inj)))
            inj = new_inj
            if mismatch < tol_a:
                break
        else:
            raise RuntimeError(f"islanded three-phase nodal solve did not converge: mismatch {mismatch:.3g} A")
        state["v"], state["mismatch"] = v, mismatch
        return v

    s_base_va = case.s_base_kva * 1e3
    s_rating = np.array([g.s_kva for g in net.generators]) * 1e3 / s_base_va
    pcc_rows = [idx[(pcc, k)] for k in (1, 2, 3)]

    def gen_power(x: np.ndarray, v: np.ndarray) -> np.ndarray:
        out = np.zeros(len(net.generators), complex)
        for k, (rows, yg) in enumerate(zip(gen_rows, y_gen, strict=True)):
            e = x[2 * k] * v_ln_gen[k] * np.exp(1j * x[2 * k + 1]) * rot
            out[k] = np.sum(v[rows] * np.conj(yg * (e - v[rows])))
        return out

    def residual(x: np.ndarray) -> np.ndarray:
        v = nodal(x)
        s = gen_power(x, v) / s_base_va / s_rating
        v1 = sequence_components(v[pcc_rows])[1] / v_base[pcc]
        return np.array([s[0].real - s[1].real, s[1].real - s[2].real, s[0].imag - s[1].imag,
                         s[1].imag - s[2].imag, v1.real - 1.0, v1.imag])

    # Warm start: the balanced power flow's EMF E = V + z I at each generator.
    bal = solve_power_flow(case, topology_with(case, served))
    bidx = case.bus_index()
    x0 = []
    for k, g in enumerate(net.generators):
        v_g = bal.v[bidx[g.bus]]
        i_g = np.conj(complex(bal.p_gen_pu[k], bal.q_gen_pu[k]) / v_g)
        z_pu = g.z_ohm / (v_kv[g.bus] ** 2 * 1e3 / case.s_base_kva)
        e = v_g + z_pu * i_g
        x0 += [abs(e), np.angle(e)]
    sol = so.root(residual, np.array(x0), method="hybr", options={"xtol": 1e-12, "eps": 1e-10})
    x = sol.x
    f = residual(x)
    err = float(np.max(np.abs(f)))
    if not err < tol:
        raise RuntimeError(f"islanded three-phase power flow did not converge: residual {err:.3g} ({sol.message})")
    v = state["v"]
    s_gen = gen_power(x, v)
    vg = np.append(v, 0.0)
    el_loss: dict[str, complex] = {}
    for br in net.branches:
        rows = [idx[c] if c[1] else -1 for c in br.conductors]
        vt = vg[rows]
        el_loss[br.name] = complex(np.sum(vt * np.conj(br.y_s @ vt)))
    load_p = {f"Load.{ld.name}": complex(sum((vg[a] - vg[b]) * np.conj(ld.phase_current_a(vg[a] - vg[b],
                                                                                             load_v_low_pu))
                                             for a, b in pp)) for ld, pp in zip(net.loads, pairs, strict=True)}
    emf = np.array([x[2 * k] * v_ln_gen[k] * np.exp(1j * x[2 * k + 1]) for k in range(len(net.generators))])
    return IslandResult(case.name, served, list(net.nodes), v, v_base, net.generators, s_gen, emf, int(sol.nfev),
                        err, state["mismatch"], load_p, el_loss)


__all__ = ["Branch", "DssCommand", "IslandGenerator", "IslandNetwork", "IslandResult", "Load", "Network",
           "PowerFlowResult", "Source", "build_island_network", "build_network", "parse_commands",
           "sequence_components", "solve", "solve_island"]
