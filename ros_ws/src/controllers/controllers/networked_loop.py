"""The closed loop of networked microgrids: one factory for the offline simulator (``analysis.networked_hybrid``)
and the ROS nodes of a networked run, so that the plant, its operating point and every microgrid's controller
settings are built in exactly one way (as ``controllers.closed_loop`` does for the single microgrid)."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .control_law import ControlParams, control_params_from_case

# β = this × the copy's governor response Σ S_g/(S_base R_g) (see analysis.large_ncs for the measurements that
# chose it: with factor 1 the MGCs' fast PI on the tie term destabilises the tie flows).
TIE_BIAS_FACTOR = 10.0


def area_seed(seed: int, i: int) -> int:
    """The cyber-link seed of microgrid i (0-based): the scenario's for mg1, a hash of (seed, i) for the others,
    so that the microgrids' delays and losses are independent streams."""
    if i == 0:
        return int(seed)
    return int.from_bytes(hashlib.sha256(f"{int(seed)}/mg{i + 1}".encode()).digest()[:4], "little")


@dataclass
class NetworkedLoop:
    """The networked plant at its operating point and every microgrid's controller settings."""

    net: object                      # sim_plant.networked.NetworkedMicrogrids
    model: object                    # sim_plant.networked_sim.NetworkedPlantModel
    op: object                       # sim_plant.model.Operating (the model's layout)
    params: list[ControlParams]      # per microgrid, calibrated on its own copy's operating point
    tie_bias_pu: np.ndarray          # β per microgrid
    p_tie_sched_pu: np.ndarray       # P_tie at the operating point, per microgrid


def build_networked_loop(case: str = "ieee13_microgrid", loads: Sequence[str] | None = None, n_microgrids: int = 2,
                         mgc_pi: dict | None = None) -> NetworkedLoop:
    from sim_plant.networked import NetworkSpec
    from sim_plant.networked_sim import build_networked_plant

    spec = NetworkSpec(n_microgrids=n_microgrids, case=case, loads=None if loads is None else tuple(loads))
    net, model, op = build_networked_plant(spec)
    params = []
    for m, o in zip(net.models, net.ops, strict=True):
        p = control_params_from_case(m.case, o.u, np.asarray(m.outputs(o.x, o.y), float))
        if mgc_pi is not None:
            p = replace(p, **mgc_pi)
        params.append(p)
    beta = np.array([TIE_BIAS_FACTOR * float(np.sum(p.s_ratio / p.droop_f_pu)) for p in params])
    sched = np.asarray(model.tie_powers(op.y), float)
    return NetworkedLoop(net, model, op, params, beta, sched)
