"""Networked microgrids in the graph (scenario field ``microgrids: M`` > 1): one ROS namespace per microgrid.

Every microgrid ``mgI`` (I = 1..M) runs the single microgrid's participants unchanged — cyber_link, mgc,
pcc_reporter, lc_G1.. — in the namespace ``/mgI`` (full names /mg1/mgc, /mg2/lc_G3, ...), and every topic of
its protocol is remapped into that namespace (/mg1/plant/sample, /mg1/sync/step, /mg1/field/G1/command, ...):
each microgrid's sub-graph is the single-microgrid graph, its MGC hears only its own PCC reporter and LCs and
commands only its own LCs. One plant node (``microgrid_graph.nodes.networked_plant``, in the root namespace)
simulates the whole networked plant and serves every sub-graph (its STEP, its samples, its setpoints). Global
topics: /clock, /plant/state, /run/events. A microgrid's PCC reporter also reports the tie-line power it
measures at the PCC (the Measurement's p_pu), which the plant publishes beside the sample on /mgI/plant/tie.
"""

from __future__ import annotations

import functools
import re

from .names import (
    TOPIC_DONE,
    TOPIC_FIELD_MEASUREMENT,
    TOPIC_LINK_STATUS,
    TOPIC_LOSS,
    TOPIC_MGC_COMMAND,
    TOPIC_MGC_MEASUREMENT,
    TOPIC_MGC_ROUND,
    TOPIC_SAMPLE,
    TOPIC_SETPOINT,
    TOPIC_STEP,
    TOPIC_TIE,
    topic_field_command,
)

_NS = re.compile(r"^/mg([1-9][0-9]*)(/.*)$")


def namespace(i: int) -> str:
    """The namespace of microgrid i (0-based)."""
    return f"/mg{i + 1}"


def area_topics(generators: list[str]) -> list[str]:
    """The topics of one microgrid's sub-graph (remapped into its namespace)."""
    return [TOPIC_SAMPLE, TOPIC_TIE, TOPIC_SETPOINT, TOPIC_STEP, TOPIC_DONE, TOPIC_FIELD_MEASUREMENT,
            TOPIC_MGC_MEASUREMENT, TOPIC_MGC_COMMAND, TOPIC_MGC_ROUND, TOPIC_LOSS, TOPIC_LINK_STATUS,
            *[topic_field_command(g) for g in generators]]


def in_area(topic: str, i: int) -> str:
    return namespace(i) + topic


def local_topic(topic: str) -> str:
    """/mg2/plant/sample -> /plant/sample; any other name unchanged."""
    m = _NS.match(topic)
    return m.group(2) if m else topic


def remap_args(i: int, generators: list[str]) -> list[str]:
    """--ros-args remapping rules that put a participant into microgrid i's sub-graph."""
    out = ["-r", f"__ns:={namespace(i)}"]
    for t in area_topics(generators):
        out += ["-r", f"{t}:={in_area(t, i)}"]
    return out


def area_of(node) -> int | None:
    """The microgrid (0-based) of an rclpy node from its namespace, None in the root namespace."""
    m = re.match(r"^/mg([1-9][0-9]*)$", node.get_namespace())
    return int(m.group(1)) - 1 if m else None


@functools.lru_cache(maxsize=2)
def _loop(case: str, loads: tuple | None, n: int, pi: tuple | None):
    from controllers.networked_loop import build_networked_loop

    return build_networked_loop(case, loads, n, None if pi is None else dict(pi))


def networked_loop(scenario):
    """controllers.networked_loop.build_networked_loop of a run's scenario (a ScenarioSpec), cached."""
    return _loop(scenario.case, None if scenario.loads is None else tuple(scenario.loads), scenario.microgrids,
                 None if scenario.mgc_pi is None else tuple(sorted(scenario.mgc_pi.items())))


def area_index(gnode) -> int | None:
    """Which microgrid a participant serves in a networked run (None in a single-microgrid run); a networked
    run's participant outside the /mgI namespaces is refused."""
    n = gnode.cfg.scenario.microgrids
    if n <= 1:
        return None
    i = area_of(gnode.node)
    if i is None or i >= n:
        raise SystemExit(f"{gnode.name}: a networked run ({n} microgrids) needs its participants in a namespace "
                         f"/mg1../mg{n} (got {gnode.node.get_namespace()!r})")
    return i
