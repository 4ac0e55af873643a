"""docs/foxglove/mgncs_layout.json: valid JSON in the app's export format, and every panel reads a channel
and a field that the live view publishes (microgrid_graph.live_channels), so no panel stays empty."""

from __future__ import annotations

import json
import re
from pathlib import Path

from microgrid_graph.live_channels import CH_LOG, channel_names, schema_of

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "mgncs_layout.json"
PATH_RE = re.compile(r'^(?P<topic>/[A-Za-z0-9_/]+)(?:\{(?P<key>\w+)=="(?P<val>[^"]*)"\})?\.(?P<field>\w+)$')


def _leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert set(node) >= {"first", "second", "direction"} and node["direction"] in ("row", "column"), node
    return _leaves(node["first"]) + _leaves(node["second"])


def test_layout_panels_read_published_channels():
    doc = json.loads(LAYOUT.read_text())
    assert set(doc) >= {"configById", "layout", "globalVariables", "userNodes"}
    leaves = _leaves(doc["layout"])
    assert sorted(leaves) == sorted(doc["configById"]), "every panel placed once, nothing placed that is not defined"
    channels = set(channel_names(["G1", "G2", "G3"]))
    kinds, plotted = set(), set()
    for pid, cfg in doc["configById"].items():
        kind = pid.split("!")[0]
        kinds.add(kind)
        if kind == "Plot":
            assert cfg["paths"], pid
            for s in cfg["paths"]:
                m = PATH_RE.match(s["value"])
                assert m, s["value"]
                assert m["topic"] in channels, s["value"]
                props = schema_of(m["topic"])["properties"]
                assert m["field"] in props, s["value"]
                kind_of = props[m["field"]]["type"]
                assert {"number", "integer"} & set([kind_of] if isinstance(kind_of, str) else kind_of), s["value"]
                if m["key"]:
                    assert m["key"] in props and props[m["key"]]["type"] == "string", s["value"]
                plotted.add(m["topic"])
        elif kind == "RosOut":  # the app's Log panel: it shows channels of the schema foxglove.Log
            assert cfg["topicToRender"] == CH_LOG and schema_of(CH_LOG)["title"] == "foxglove.Log"
        else:
            assert cfg["topicPath"] in channels, (pid, cfg)
    assert {"Plot", "RosOut"} <= kinds
    # what the issue asks the view to show: f_PCC, V_PCC, P/Q per generator, delays
    assert {"/mgncs/pcc", "/mgncs/generator/G1", "/mgncs/generator/G2", "/mgncs/generator/G3",
            "/mgncs/delay"} <= plotted
