"""Names of the graph: nodes and topics (with their message types and who publishes and reads them)."""

from __future__ import annotations

PLANT = "plant"
MGC = "mgc"
LINK = "cyber_link"
PCC_REPORTER = "pcc_reporter"


def lc_name(generator: str) -> str:
    return f"lc_{generator}"


TOPIC_CLOCK = "/clock"                      # rosgraph_msgs/Clock            plant -> anyone
TOPIC_SAMPLE = "/plant/sample"              # PlantSample                    plant -> reporters (local)
TOPIC_STATE = "/plant/state"                # PlantState                     plant -> recorder
TOPIC_APPLIED = "/plant/applied"            # Setpoint (achieved time)       plant -> recorder (realtime)
TOPIC_SETPOINT = "/plant/setpoint"          # Setpoint                       LCs -> plant (local)
TOPIC_STEP = "/sync/step"                   # SyncStep STEP/END              plant -> participants
TOPIC_DONE = "/sync/done"                   # SyncStep READY/DONE/END-ack    participants -> plant
TOPIC_FIELD_MEASUREMENT = "/field/measurement"  # Measurement                reporters -> cyber link
TOPIC_MGC_MEASUREMENT = "/mgc/measurement"  # Measurement (delivered)        cyber link -> MGC
TOPIC_MGC_COMMAND = "/mgc/command"          # Command                        MGC -> cyber link
TOPIC_MGC_ROUND = "/mgc/round"              # SyncStep (the MGC's DONE)      MGC -> LCs
TOPIC_LOSS = "/link/loss"                   # LossNotice                     cyber link -> MGC, plant
TOPIC_LINK_STATUS = "/link/status"          # LinkStatus                     cyber link -> anyone
TOPIC_EVENTS = "/run/events"                # RunEvent                       any -> recorder
TOPIC_TIE = "/plant/tie"                    # PlantSample (networked: P_tie)  plant -> PCC reporter


def participants(generators: list[str]) -> list[str]:
    """Every node that answers the lockstep steps (all but the plant and the recorder)."""
    return [LINK, MGC, PCC_REPORTER, *[lc_name(g) for g in generators]]


def topic_field_command(generator: str) -> str:
    """Command (delivered) from the cyber link to one LC."""
    return f"/field/{generator}/command"



MI = "microgrid_interfaces/msg/"


def recorded_topics(generators: list[str], microgrids: int = 1) -> list[tuple[str, str]]:
    """Every topic of the graph with its type (what the recorder subscribes to); networked microgrids: every
    microgrid's topics in its namespace (microgrid_graph.areas)."""
    if microgrids > 1:
        from .areas import area_topics, in_area

        local = set(area_topics(generators))
        types = dict(recorded_topics(generators)) | {TOPIC_TIE: MI + "PlantSample"}
        glob = [(t, ty) for t, ty in recorded_topics(generators) if t not in local]
        return glob + [(in_area(t, i), types[t]) for i in range(microgrids) for t in area_topics(generators)]
    return [
        (TOPIC_CLOCK, "rosgraph_msgs/msg/Clock"), (TOPIC_SAMPLE, MI + "PlantSample"), (TOPIC_STATE, MI + "PlantState"),
        (TOPIC_APPLIED, MI + "Setpoint"), (TOPIC_SETPOINT, MI + "Setpoint"), (TOPIC_STEP, MI + "SyncStep"),
        (TOPIC_DONE, MI + "SyncStep"), (TOPIC_FIELD_MEASUREMENT, MI + "Measurement"),
        (TOPIC_MGC_MEASUREMENT, MI + "Measurement"), (TOPIC_MGC_COMMAND, MI + "Command"),
        (TOPIC_MGC_ROUND, MI + "SyncStep"),
        (TOPIC_LOSS, MI + "LossNotice"), (TOPIC_LINK_STATUS, MI + "LinkStatus"), (TOPIC_EVENTS, MI + "RunEvent"),
        *[(topic_field_command(g), MI + "Command") for g in generators],
    ]


def expected_readers(topic: str, cfg) -> int:
    """Subscriptions a topic has once the whole graph is up (the recorder, if in the run, reads every
    topic). Nodes announce READY only when their publishers see that many, so that no reader, the
    recorder included, misses the first messages of the run."""
    from .areas import local_topic

    topic = local_topic(topic)  # networked microgrids: every microgrid's sub-graph is the single one
    ng = len(cfg.generators)
    graph = {TOPIC_TIE: 1,TOPIC_SAMPLE: 1 + ng, TOPIC_STEP: len(cfg.participants), TOPIC_DONE: 1,
             TOPIC_FIELD_MEASUREMENT: 1, TOPIC_MGC_MEASUREMENT: 1, TOPIC_MGC_COMMAND: 1, TOPIC_MGC_ROUND: ng,
             TOPIC_SETPOINT: 1, TOPIC_LOSS: 1 + ng, TOPIC_CLOCK: 0, TOPIC_STATE: 0, TOPIC_APPLIED: 0,
             TOPIC_LINK_STATUS: 0, TOPIC_EVENTS: 0}
    graph.update({topic_field_command(g): 1 for g in cfg.generators})
    if topic not in graph:
        return 0
    return graph[topic] + (1 if cfg.recorder else 0)


