"""The ANDES counterpart of a sim_plant case, and the eigenvalue comparison of the two.

Used by ``test_andes_crosscheck.py`` (pytest marker ``andes``) and, run as a script, prints the
tables of ``docs/andes_crosscheck.md``:

    python tests/andes/andes_case.py            # needs the optional extra: requirements-andes.txt

Model mapping (sim_plant -> ANDES 2.0; details and reasons in docs/andes_crosscheck.md):

- network: Bus, Line (lines in ohms -> p.u. on the system base), Line with ``trans=1`` for XFM-1
  (on its own rating, ANDES converts), Shunt for the capacitors (on their own rating);
- loads: PQ (power at the power-flow voltage) replaced in the dynamics by ZIP with 100 % of the
  OpenDSS model code's component (1 -> P, 2 -> Z, 5 -> I);
- two-axis machine: GENROU with ``Td20 = Tq20 = 0`` (its sub-transient states become algebraic,
  which is exactly the two-axis model) and no saturation (``S10 = 0, S12 = 1``);
- DC1A-type AVR: IEEET1 (TR lag, KA/TA anti-windup lag, TE integrator with KE + SE, KF/TF rate
  feedback), the exponential saturation fitted by IEEET1's quadratic one at the operating point;
  the reactive droop ``kv_droop_pu * Q`` in the measurement: IEEEVC, |V + j xc I| ~ V + xc Q / V
  with xc = K_V S_base / S_machine (``droop=True``). IEEEVC computes its output in a VarService,
  which ANDES does not differentiate (the AVR loop is open in EIG), so ``complete_ieeevc_jacobian``
  adds the missing partial derivatives of IEEEVC's own expression; ``droop=False`` leaves the
  compensator out (stock ANDES);
- PSAT type-I governor: IEEEG1 (K = 1/R, lead-lag T2/T1 = t3/tc, valve servo T3 = ts, ``T4 = 0``,
  K1 = t4/t5 with T5 = t5 and K3 = 1 - t4/t5: the same transfer function, blocks in another order);
- PCC frequency block: BusFreq (its Tf is the lag = our ``tw_s``, its Tw the washout = our ``tf_s``).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from sim_plant.case import Case, load_case
from sim_plant.linearize import linearize
from sim_plant.model import PlantModel
from sim_plant.network import Topology
from sim_plant.powerflow import PowerFlowResult, solve_power_flow

# Sub-transient data for the optional 6th-order GENROU sensitivity run (typical values, Kundur
# Table 4.2 ranges): x''d = x''q = 0.2, xl = 0.1, T''d0 = 0.03 s, T''q0 = 0.05 s.
SUBTRANSIENT_TYPICAL = {"xd2": 0.2, "xq2": 0.2, "xl": 0.1, "Td20": 0.03, "Tq20": 0.05}
# With Td20 = Tq20 = 0 the sub-transient reactance cancels out of the equations; any value below
# x'd and x'q initialises.
SUBTRANSIENT_LIMIT = {"xd2": 0.2, "xq2": 0.2, "xl": 0.0, "Td20": 0.0, "Tq20": 0.0}
SATURATION_HALF_WIDTH = 0.1   # E1, E2 = efd0 -/+ this, both on our curve ae * exp(be * efd)


def without_droop(case: Case) -> Case:
    """The case with the AVRs' reactive droop compensation switched off (kv_droop_pu = 0)."""
    gens = tuple(dataclasses.replace(g, avr=dataclasses.replace(g.avr, kv_droop_pu=0.0))
                 for g in case.generators)
    return dataclasses.replace(case, generators=gens)


def prepare_pycode(target: Path) -> Path:
    """A folder for ANDES's generated code. ANDES writes it on first use (~20 s); a copy of an
    existing ``~/.andes/pycode`` is taken if there is one, so nothing is written outside ``target``
    (stale or broken code is regenerated into ``target`` by ANDES itself)."""
    target = Path(target)
    cache = Path.home() / ".andes" / "pycode"
    use_cache = (cache / "__init__.py").is_file() and not os.environ.get("MGNCS_ANDES_NO_CACHE")
    if use_cache and not target.exists():
        shutil.copytree(cache, target)
    return target


@dataclass
class AndesResult:
    system: object           # andes.System after power flow, TDS initialisation and EIG
    pf: PowerFlowResult      # our power flow (the setpoints given to ANDES)
    flow: dict               # ANDES's power flow: bus v, a; generator p, q (case order; system base)
    A: np.ndarray            # ANDES's state matrix (after its own elimination of zero-Tf states)
    names: list[str]         # ANDES state names, e.g. "omega GENROU G1"
    mu: np.ndarray           # ANDES's EIG eigenvalues (includes the absolute-angle zero)


def build_andes(case: Case, pycode_path: Path, topology: Topology | None = None, *,
                subtransient: dict | None = None, saturation: bool = True,
                droop: bool = False) -> AndesResult:
    """Build the ANDES system for ``case``, solve its power flow from our setpoints, run EIG.

    Setpoints from our power flow (no slack bus in the classic sense there): the first generator
    is ANDES's Slack (|V|, angle), the others PV (P, |V|); every load is a PQ with its power at our
    power-flow voltage. ANDES then solves its own network; ``test_power_flow_agrees`` checks that
    it lands on our operating point (slack P, every Q, every bus voltage).
    """
    import andes

    sub = SUBTRANSIENT_LIMIT if subtransient is None else subtransient
    pf = solve_power_flow(case, topology)
    topo = pf.topology
    sb_mva = case.s_base_kva / 1000.0
    opts = [f"System.mva={sb_mva!r}", f"System.freq={case.f_hz!r}", "PFlow.tol=1e-9", "PFlow.max_iter=50",
            # ZIP replaces every PQ in the dynamics; in the power flow the PQ is constant power.
            "PQ.pq2z=0", "PQ.p2p=1", "PQ.q2q=1", "PQ.p2z=0", "PQ.q2z=0"]
    ss = andes.System(default_config=True, no_output=True, pycode_path=str(pycode_path), config_option=opts)
    idx = case.bus_index()
    vkv = {b.name: b.v_kv for b in case.buses}

    for i, b in enumerate(case.buses):
        ss.add("Bus", dict(idx=b.name, name=b.name, Vn=b.v_kv, v0=float(pf.vm[i]),
                           a0=float(np.angle(pf.v[i]))))
    for ln in case.lines:
        if not topo.lines_closed[ln.name]:
            continue
        z_base = vkv[ln.from_bus] ** 2 / sb_mva
        ss.add("Line", dict(idx=ln.name, name=ln.name, bus1=ln.from_bus, bus2=ln.to_bus, Sn=sb_mva,
                            fn=case.f_hz, Vn1=vkv[ln.from_bus], Vn2=vkv[ln.to_bus], r=ln.r_ohm / z_base,
                            x=ln.x_ohm / z_base, b=ln.b_us * 1e-6 * z_base))
    for tr in case.transformers:   # on its own rating: ANDES converts to the system base
        ss.add("Line", dict(idx=tr.name, name=tr.name, bus1=tr.from_bus, bus2=tr.to_bus, Sn=tr.s_kva / 1000.0,
                            fn=case.f_hz, Vn1=vkv[tr.from_bus], Vn2=vkv[tr.to_bus], r=tr.r_pct / 100.0,
                            x=tr.x_pct / 100.0, trans=1, tap=1.0, phi=0.0))
    for cap in case.capacitors:    # b = 1 p.u. on the bank's own rating at its bus voltage
        ss.add("Shunt", dict(idx=cap.name, name=cap.name, bus=cap.bus, Sn=cap.q_kvar / 1000.0,
                             Vn=vkv[cap.bus], fn=case.f_hz, g=0.0, b=1.0))
    if topo.faults:
        raise NotImplementedError(f"faults {sorted(topo.faults)} are not mapped to ANDES")
    p_load, q_load = pf.load_powers_pu()
    for k, ld in enumerate(case.loads):
        if not topo.loads_on[ld.name]:
            continue
        ss.add("PQ", dict(idx=f"PQ_{ld.name}", name=ld.name, bus=ld.bus, Vn=vkv[ld.bus],
                          p0=float(p_load[k]), q0=float(q_load[k])))
        kp, ki, kz = {1: (100.0, 0.0, 0.0), 5: (0.0, 100.0, 0.0), 2: (0.0, 0.0, 100.0)}[ld.model]
        ss.add("ZIP", dict(idx=f"ZIP_{ld.name}", pq=f"PQ_{ld.name}", kpp=kp, kpi=ki, kpz=kz,
                           kqp=kp, kqi=ki, kqz=kz))

    plant = PlantModel(case, topo)
    efd0 = plant.initialise(pf).x[plant.i_efd]   # operating point of the saturation fit
    for k, g in enumerate(case.generators):
        i = idx[g.bus]
        s_mva = g.s_kva / 1000.0
        stat = dict(idx=f"SG_{g.name}", name=g.name, bus=g.bus, Sn=s_mva, Vn=vkv[g.bus],
                    p0=float(pf.p_gen_pu[k]), q0=float(pf.q_gen_pu[k]), v0=float(pf.vm[i]))
        if k == 0:
            ss.add("Slack", dict(stat, a0=float(np.angle(pf.v[i]))))
        else:
            ss.add("PV", stat)
        m, a, v = g.machine, g.avr, g.governor
        ss.add("GENROU", dict(idx=g.name, name=g.name, bus=g.bus, gen=f"SG_{g.name}", Sn=s_mva, Vn=vkv[g.bus],
                              fn=case.f_hz, M=2.0 * m.h_s, D=m.d_pu, ra=m.ra_pu, xd=m.xd_pu, xq=m.xq_pu,
                              xd1=m.xd1_pu, xq1=m.xq1_pu, Td10=m.td01_s, Tq10=m.tq01_s,
                              S10=0.0, S12=1.0, **sub))
        if saturation and a.ae > 0:
            e1, e2 = efd0[k] - SATURATION_HALF_WIDTH, efd0[k] + SATURATION_HALF_WIDTH
            sat = dict(E1=float(e1), SE1=float(a.ae * np.exp(a.be * e1)),
                       E2=float(e2), SE2=float(a.ae * np.exp(a.be * e2)))
        else:
            sat = dict(E1=0.0, SE1=0.0, E2=1.0, SE2=0.0)   # ANDES: SE2 = 0 disables saturation
        ss.add("IEEET1", dict(idx=f"AVR_{g.name}", syn=g.name, TR=a.tr_s, KA=a.ka, TA=a.ta_s,
                              VRMAX=a.vr_max_pu, VRMIN=a.vr_min_pu, KE=a.ke, TE=a.te_s, KF=a.kf, TF=a.tf_s,
                              **sat))
        lead = v.t4_s / v.t5_s
        ss.add("IEEEG1", dict(idx=f"GOV_{g.name}", syn=g.name, K=1.0 / v.r_pu, T1=v.tc_s, T2=v.t3_s,
                              T3=v.ts_s, UO=1e3, UC=-1e3, PMAX=v.p_max_pu, PMIN=v.p_min_pu, T4=0.0, K1=lead,
                              T5=v.t5_s, K3=1.0 - lead, T6=0.0, T7=0.0,
                              K2=0.0, K4=0.0, K5=0.0, K6=0.0, K7=0.0, K8=0.0))
        if droop:   # |V + j xc I| with I on the system base: xc = K_V * S_base / S_machine
            ss.add("IEEEVC", dict(idx=f"VC_{g.name}", avr=f"AVR_{g.name}", rc=0.0,
                                  xc=a.kv_droop_pu * sb_mva / s_mva))
    ss.add("BusFreq", dict(idx="BF_pcc", name="f_pcc", bus=case.pcc_bus, Tf=case.freq_tw_s, Tw=case.freq_tf_s,
                           fn=case.f_hz))
    ss.setup()
    if not ss.PFlow.run():
        raise RuntimeError("ANDES power flow did not converge")
    # (read before the TDS initialisation, which switches the replaced static generators off)
    flow = {"v": ss.Bus.v.v.copy(), "a": ss.Bus.a.v.copy(),
            "p": np.concatenate([ss.Slack.p.v, ss.PV.p.v]), "q": np.concatenate([ss.Slack.q.v, ss.PV.q.v])}
    ss.TDS.init()
    if not ss.TDS.initialized:
        raise RuntimeError("ANDES TDS initialisation failed")
    if droop:
        complete_ieeevc_jacobian(ss)
    if not ss.EIG.run():
        raise RuntimeError("ANDES EIG failed")
    A = np.array(ss.EIG.As, dtype=float)
    return AndesResult(ss, pf, flow, A, [str(n) for n in ss.EIG.x_name], np.asarray(ss.EIG.mu))


def complete_ieeevc_jacobian(ss) -> None:
    """Add to ANDES's gy the derivatives of IEEEVC's compensated voltage that it leaves out.

    IEEEVC computes V_CT = |(vd + j vq) + (rc + j xc)(Id + j Iq)| in a VarService, which ANDES
    evaluates numerically and does not differentiate (by design: "for non-differentiable
    equations"), so in EIG the compensator output is frozen and the AVR loop is open. The missing
    entries are the partial derivatives of ANDES's own expression at the operating point.
    """
    from andes.shared import spmatrix

    vc = ss.IEEEVC
    c = (vc.vd.v + 1j * vc.vq.v) + (vc.rc.v + 1j * vc.xc.v) * (vc.Id.v + 1j * vc.Iq.v)
    z = vc.rc.v + 1j * vc.xc.v
    dc = {"vd": c / abs(c), "vq": -1j * c / abs(c),              # d|c|/dx = Re(conj(c) dc/dx) / |c|
          "Id": np.conj(z) * c / abs(c), "Iq": np.conj(1j * z) * c / abs(c)}
    rows, cols, vals = [], [], []
    for var, d in dc.items():
        rows += [int(k) for k in vc.vcomp.a]
        cols += [int(k) for k in getattr(vc, var).a]
        vals += [float(x) for x in np.real(d)]
    m = ss.dae.m
    ss.dae.gy += spmatrix(vals, rows, cols, (m, m), "d")


def ours(case: Case, topology: Topology | None = None):
    """Our reduced linear model (34 states, absolute angle removed)."""
    return linearize(PlantModel(case, topology))


# --- physical quantities that exist in both models, in the same units (machine base) --------------
_SHARED = {  # ours state prefix -> ANDES "var model device" pattern
    "omega": "omega GENROU {g}", "eq1": "e1q GENROU {g}", "ed1": "e1d GENROU {g}",
    "vm": "LG_y IEEET1 AVR {g}", "vr": "LA_y IEEET1 AVR {g}", "efd": "INT_y IEEET1 AVR {g}",
}
_GROUP_OURS = {"delta": "rotor", "omega": "rotor", "eq1": "field", "ed1": "field", "vm": "avr", "vr": "avr",
               "rf": "avr", "efd": "avr", "tg1": "governor", "tg2": "governor", "tg3": "governor"}
_GROUP_ANDES = {"GENROU": {"delta": "rotor", "omega": "rotor", "e1q": "field", "e1d": "field", "e2d": "field",
                           "e2q": "field"},
                "IEEET1": "avr", "IEEEG1": "governor", "BusFreq": "pcc_freq"}


def ours_group(name: str) -> tuple[str, str]:
    """('rotor' | 'field' | 'avr' | 'governor' | 'pcc_freq', generator name or 'pcc')."""
    if name in ("f_pcc",) or name.startswith("xf_pcc"):
        return "pcc_freq", "pcc"
    prefix, gen = name.split("_")[0], name.split("_")[1]
    return _GROUP_OURS[prefix], gen


def andes_group(name: str) -> tuple[str, str]:
    var, model, dev = name.split(" ", 2)
    if model == "BusFreq":
        return "pcc_freq", "pcc"
    gen = dev.split()[-1] if model != "GENROU" else dev
    grp = _GROUP_ANDES[model]
    return (grp[var] if isinstance(grp, dict) else grp), gen


@dataclass
class Modes:
    lam: np.ndarray          # eigenvalues
    V: np.ndarray            # right eigenvectors (columns)
    P: np.ndarray            # participation factors, states x modes, each column sums to 1
    names: list[str]
    groups: list[tuple[str, str]]

    def group_share(self, j: int, group: str) -> float:
        return float(sum(self.P[i, j] for i, g in enumerate(self.groups) if g[0] == group))

    def dominant(self, j: int, n: int = 3) -> list[str]:
        return [self.names[i] for i in np.argsort(-self.P[:, j])[:n]]


def modes_of(A: np.ndarray, names: list[str], grouper, drop_zero: bool = False) -> Modes:
    lam, V = np.linalg.eig(A)
    W = np.linalg.inv(V)
    P = np.abs(V * W.T)
    P /= P.sum(axis=0, keepdims=True)
    if drop_zero:   # ANDES keeps the absolute rotor angle: one structural zero eigenvalue
        k = int(np.argmin(np.abs(lam)))
        keep = np.array([i for i in range(len(lam)) if i != k])
        lam, V, P = lam[keep], V[:, keep], P[:, keep]
    return Modes(lam, V, P, list(names), [grouper(n) for n in names])


def zero_mode(A: np.ndarray) -> float:
    return float(np.min(np.abs(np.linalg.eigvals(A))))


def shared_index(ours_names: list[str], andes_names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the same physical quantities (speeds, EMFs, AVR voltages, field voltage) in both."""
    io, ia = [], []
    for i, n in enumerate(ours_names):
        prefix, _, gen = n.partition("_")
        if prefix in _SHARED:
            target = _SHARED[prefix].format(g=gen)
            if target in andes_names:
                io.append(i)
                ia.append(andes_names.index(target))
    return np.array(io), np.array(ia)


def shape_similarity(mo: Modes, ma: Modes, i: int, j: int, io: np.ndarray, ia: np.ndarray) -> float:
    """|cos| between the two right eigenvectors restricted to the shared physical states (1 = same
    mode shape; meaningful only where those states take part)."""
    vo, va = mo.V[io, i], ma.V[ia, j]
    den = np.linalg.norm(vo) * np.linalg.norm(va)
    return float(abs(np.vdot(vo, va)) / den) if den > 1e-12 else 0.0


def match(mo: Modes, ma: Modes, io: np.ndarray, ia: np.ndarray, shape_weight: float = 1.0) -> np.ndarray:
    """One-to-one assignment ours -> ANDES minimising eigenvalue distance (relative) plus
    ``shape_weight * (1 - shape similarity)`` (mode shapes on the shared states)."""
    n = len(mo.lam)
    C = np.empty((n, len(ma.lam)))
    for i in range(n):
        for j in range(len(ma.lam)):
            d = abs(mo.lam[i] - ma.lam[j]) / max(abs(mo.lam[i]), 1.0)
            C[i, j] = d + shape_weight * (1.0 - shape_similarity(mo, ma, i, j, io, ia))
    _, cols = linear_sum_assignment(C)
    return cols


def classify(mo: Modes, i: int) -> str:
    """Mode label from our participation factors and the eigenvalue."""
    lam = mo.lam[i]
    shares = {g: mo.group_share(i, g) for g in ("rotor", "field", "avr", "governor", "pcc_freq")}
    top = max(shares, key=shares.get)
    osc = abs(lam.imag) > 1e-6
    if top == "rotor" and osc:
        common = shares["governor"] >= 0.2
        return "electromechanical (common)" if common else "electromechanical (inter-machine)"
    if top == "governor" and osc and shares["rotor"] > 0.2:
        return "electromechanical (common)"
    return {"rotor": "rotor", "field": "field (flux decay)", "avr": "exciter / AVR", "governor": "governor",
            "pcc_freq": "PCC frequency measurement"}[top] + ("" if not osc else " (oscillatory)")


@dataclass
class Row:
    label: str
    ours: complex
    andes: complex
    similarity: float
    states: list[str]

    @property
    def freq_hz(self) -> tuple[float, float]:
        return abs(self.ours.imag) / (2 * np.pi), abs(self.andes.imag) / (2 * np.pi)

    @property
    def damping(self) -> tuple[float, float]:
        return (-self.ours.real / abs(self.ours), -self.andes.real / abs(self.andes))

    @property
    def rel_diff(self) -> float:
        return abs(self.ours - self.andes) / abs(self.ours)


def compare(lin, res: AndesResult) -> list[Row]:
    """Matched modes (each complex pair once, ours' positive-imaginary member), slowest first."""
    mo = modes_of(lin.A, lin.state_names, ours_group)
    ma = modes_of(res.A, res.names, andes_group, drop_zero=True)
    io, ia = shared_index(lin.state_names, res.names)
    cols = match(mo, ma, io, ia)
    rows = []
    for i in np.argsort(-mo.lam.real + 1e-9 * np.abs(mo.lam.imag)):
        if mo.lam[i].imag < -1e-9:
            continue
        j = cols[i]
        rows.append(Row(classify(mo, i), complex(mo.lam[i]), complex(ma.lam[j]),
                        shape_similarity(mo, ma, i, j, io, ia), mo.dominant(i)))
    return rows


def fmt_eig(z: complex) -> str:
    return f"{z.real:.4f}" if abs(z.imag) < 1e-6 else f"{z.real:.4f} ± {abs(z.imag):.4f}j"


def markdown(rows: list[Row], notes: dict[str, str] | None = None) -> str:
    notes = notes or {}
    out = ["| mode | ours λ (1/s) | ANDES λ (1/s) | f ours / ANDES (Hz) | ζ ours / ANDES | |Δλ|/|λ| | shape "
           "| dominant states (ours) | explanation |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fo, fa = r.freq_hz
        zo, za = r.damping
        f = f"{fo:.3f} / {fa:.3f}" if fo > 1e-6 or fa > 1e-6 else "– / –"
        sim = f"{r.similarity:.3f}" if r.similarity > 0 else "–"
        out.append(f"| {r.label} | {fmt_eig(r.ours)} | {fmt_eig(r.andes)} | {f} | {zo:.3f} / {za:.3f} | "
                   f"{r.rel_diff:.1e} | {sim} | {', '.join(r.states)} | {notes.get(r.label, '')} |")
    return "\n".join(out)


def combined_markdown(base: list[Row], others: dict[str, list[Row]]) -> str:
    """One row per mode of ``base`` (ours vs the first ANDES variant), other variants beside it."""
    heads = " | ".join(f"{k} | Δ" for k in others)
    out = [f"| mode | ours λ (1/s) | f (Hz), ζ ours | {heads} | dominant states (ours) |",
           "|---|---|---|" + "---|---|" * len(others) + "---|"]
    for k, r in enumerate(base):
        fo, zo = r.freq_hz[0], r.damping[0]
        cells = []
        for rows in others.values():
            q = rows[k]
            assert abs(q.ours - r.ours) < 1e-12
            cells.append(f"{fmt_eig(q.andes)} | {q.rel_diff:.1e}")
        fz = f"{fo:.3f}, {zo:.3f}" if fo > 1e-6 else "–"
        out.append(f"| {r.label} | {fmt_eig(r.ours)} | {fz} | {' | '.join(cells)} | {', '.join(r.states)} |")
    return "\n".join(out)


def main() -> None:  # pragma: no cover - documentation helper
    import tempfile
    import time

    import andes

    case = load_case()
    with tempfile.TemporaryDirectory() as tmp:
        pyc = prepare_pycode(Path(tmp) / "pycode")
        t0 = time.time()
        stock = build_andes(case, pyc)
        print(f"ANDES {andes.__version__}, build + PF + EIG {time.time() - t0:.1f} s, "
              f"{stock.A.shape[0]} states, zero mode {zero_mode(stock.A):.2e}")
        vc = build_andes(case, pyc, droop=True)
        sub = build_andes(case, pyc, subtransient=SUBTRANSIENT_TYPICAL, droop=True)
        print("\n### like-for-like: ours with kv_droop_pu = 0 vs ANDES without compensator\n")
        print(markdown(compare(ours(without_droop(case)), stock)))
        lin = ours(case)
        print("\n### the case as is\n")
        print(combined_markdown(compare(lin, vc), {"ANDES, IEEEVC (Jacobian completed)": compare(lin, vc),
                                                   "ANDES, no compensator": compare(lin, stock),
                                                   "ANDES, 6th-order GENROU + IEEEVC": compare(lin, sub)}))


if __name__ == "__main__":
    main()
