"""Writes mgncs_layout.json: the Foxglove app layout of the live view (`mgncs run/replay ... --foxglove`).

The file is in the format the app exports and imports (Layouts -> Import from file): panels by id in
``configById`` and a split tree in ``layout``. The SDK's own ``foxglove.layouts`` module writes a newer,
different document (``{"version": 1, "content": ...}``) meant for the SDK's app links, so the export format
is built here by hand. Channels and fields: microgrid_graph/live_channels.py. Generators G1..G3 (the
ieee13_microgrid case). Run: python docs/foxglove/make_layout.py
"""

from __future__ import annotations

import json
from pathlib import Path

GENERATORS = ("G1", "G2", "G3")


def series(path: str, label: str) -> dict:
    # receiveTime: the message's log time, which the live view sets to the simulation time it describes
    return {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label}


def plot(title: str, paths: list[dict]) -> dict:
    return {"paths": paths, "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
            "legendDisplay": "floating", "showPlotValuesInLegend": True, "isSynced": True, "xAxisVal": "timestamp",
            "sidebarDimension": 240, "foxglovePanelTitle": title}


def per_generator(field: str) -> list[dict]:
    return [series(f"/mgncs/generator/{g}.{field}", g) for g in GENERATORS]


def layout() -> dict:
    panels = {
        "Plot!fpcc": plot("PCC frequency f_PCC [pu]", [series("/mgncs/pcc.f_pcc_pu", "f_PCC")]),
        "Plot!vpcc": plot("PCC voltage V_PCC [pu]", [series("/mgncs/pcc.v_pcc_pu", "V_PCC")]),
        "Plot!p": plot("active power P [pu on S_base]", per_generator("p_pu")),
        "Plot!q": plot("reactive power Q [pu on S_base]", per_generator("q_pu")),
        "Plot!omega": plot("rotor speed omega [pu]", per_generator("omega_pu")),
        "Plot!vgen": plot("terminal voltage V [pu]", per_generator("v_pu")),
        "Plot!delay": plot("sample-to-application delay [s], by application time", [
            *[series(f'/mgncs/delay{{generator=="{g}"}}.delay_s', f"achieved {g}") for g in GENERATORS],
            series('/mgncs/delay{generator=="G1"}.configured_delay_s', "configured G1")]),
        "Plot!excess": plot("achieved - configured delay [s]", [
            series(f'/mgncs/delay{{generator=="{g}"}}.excess_delay_s', g) for g in GENERATORS]),
        "Plot!loss": plot("link: messages lost (cumulative)", [
            series('/mgncs/link/status{leg=="up"}.lost', "up (reports)"),
            series('/mgncs/link/status{leg=="down"}.lost', "down (commands)")]),
        "RosOut!events": {"searchTerms": [], "minLogLevel": 1, "topicToRender": "/mgncs/log",
                          "foxglovePanelTitle": "run events (/run/events)"},
        "Table!losses": {"topicPath": "/mgncs/link/loss", "foxglovePanelTitle": "lost reports and commands"},
    }

    def split(direction: str, first, second, pct: float = 50) -> dict:
        return {"first": first, "second": second, "direction": direction, "splitPercentage": pct}

    pcc = split("column", "Plot!fpcc", "Plot!vpcc")
    powers = split("column", "Plot!p", "Plot!q")
    machines = split("column", "Plot!omega", "Plot!vgen")
    delays = split("column", "Plot!delay", split("column", "Plot!excess", "Plot!loss"), 40)
    log = split("column", "RosOut!events", "Table!losses", 60)
    tree = split("row", split("row", pcc, powers), split("row", split("row", machines, delays), log, 70), 40)
    return {"configById": panels, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": tree}


if __name__ == "__main__":
    out = Path(__file__).with_name("mgncs_layout.json")
    out.write_text(json.dumps(layout(), indent=2) + "\n")
    print(f"wrote {out}")
