"""The closed loop of a case: one factory for every consumer (the offline simulator, the ROS nodes and
the analyser), so that the plant model, its operating point and the controller parameters are built
from the case and the served loads in exactly one way."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .control_law import ControlParams, control_params_from_case


@dataclass(frozen=True)
class ClosedLoop:
    case: object              # sim_plant.case.Case
    model: object             # sim_plant.model.PlantModel
    op: object                # sim_plant.model.Operating: the initial operating point
    outputs0: np.ndarray      # plant outputs at op (f_pcc, v_pcc, p_G*, q_G*; three-phase: then vuf_*)
    params: ControlParams     # MGC and LC parameters, consistent with op


PLANT_MODELS = ("balanced", "three_phase")


def build_closed_loop(case="ieee13_microgrid", loads: Sequence[str] | None = None,
                      plant_model: str = "balanced") -> ClosedLoop:
    """Case (a built-in name, a path, or a loaded ``Case``) and served switchable loads (None: the
    case's default) -> plant model at its initial operating point and the controller parameters.

    ``plant_model``: "balanced" (``sim_plant.model.PlantModel``, positive sequence) or "three_phase"
    (``sim_plant.three_phase_model.ThreePhasePlantModel``, the unbalanced feeder of the DSS file)."""
    from sim_plant.case import Case, load_case
    from sim_plant.model import PlantModel
    from sim_plant.powerflow import topology_with

    if plant_model not in PLANT_MODELS:
        raise ValueError(f"plant_model: unknown plant model {plant_model!r} (known: {', '.join(PLANT_MODELS)})")
    c = case if isinstance(case, Case) else load_case(case)
    topo = topology_with(c, None if loads is None else list(loads))
    if plant_model == "three_phase":
        from sim_plant.three_phase_model import ThreePhasePlantModel

        model = ThreePhasePlantModel(c, topo)
    else:
        model = PlantModel(c, topo)
    op = model.initialise()
    y0 = np.asarray(model.outputs(op.x, op.y), float)
    return ClosedLoop(c, model, op, y0, control_params_from_case(c, op.u, y0))
