"""The PCC reporter (RTU/PMU at the point of common coupling): PCC frequency and voltage every sample.

    python -m microgrid_graph.nodes.pcc_reporter --ros-args -p config:=RUN/run_config.json

Reads /plant/sample, publishes Measurement(source "PCC", f_pu, v_pu) on /field/measurement (to the
cyber link) and answers the lockstep steps on /sync/done. In a networked run (microgrid_graph.areas) the PCC
is the tie bus, and the reporter also measures the tie-line power sent out of its microgrid: it reads it from
/plant/tie (a PlantSample whose p_pu is that power) and reports it as the Measurement's p_pu; a sample is
reported once both have arrived.
"""

from __future__ import annotations

import math
import sys

from ..areas import area_index
from ..names import PCC_REPORTER, PLANT, TOPIC_TIE
from ..node_base import main_wrapper
from ..participant import NAN
from ..qos import protocol_qos
from .reporting import Reporter


class PccReporterNode(Reporter):
    source = "PCC"

    def __init__(self):
        super().__init__(PCC_REPORTER)
        self.area = area_index(self)
        self._tie: dict[int, float] = {}
        self._held: dict[int, object] = {}  # samples whose tie power has not arrived yet
        if self.area is not None:
            from microgrid_interfaces.msg import PlantSample

            def check_tie(s):
                if list(s.generators) != ["tie"] or len(s.p_pu) != 1 or not math.isfinite(s.p_pu[0]):
                    return f"generators = {list(s.generators)!r}, p_pu = {list(s.p_pu)!r}"
                return None

            self.channels.subscription(PlantSample, TOPIC_TIE, self._on_tie_msg, protocol_qos(), senders=[PLANT],
                                       check=check_tie)

    def _on_sample_msg(self, msg) -> None:
        k = int(msg.sample_index)
        if self.area is not None and k not in self._tie:
            self.touch()
            self._held[k] = msg
            return
        super()._on_sample_msg(msg)

    def _on_tie_msg(self, msg) -> None:
        self.touch()
        k = int(msg.sample_index)
        self._tie[k] = float(msg.p_pu[0])
        held = self._held.pop(k, None)
        if held is not None:
            super()._on_sample_msg(held)

    def measurement_values(self, s):
        p = NAN if self.area is None else self._tie.pop(int(s.sample_index))
        return p, NAN, float(s.v_pcc_pu), float(s.f_pcc_pu)

    def on_end(self, msg) -> None:
        self.write_summary({"reports": self.reports, "sent": self.sent_times, "end_status": self.end_status})


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(PccReporterNode, argv)


if __name__ == "__main__":
    sys.exit(main())
