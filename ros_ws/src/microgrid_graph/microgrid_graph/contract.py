"""The participant contract of a run: what an external implementation of a node (``mgncs run --external``,
``mgncs check-participant``) reads to take part, as plain JSON (``contract.json`` in the run directory).

docs/participant_contract.md describes the contract (topics, types, QoS, the lockstep handshake, timing,
authentication); this file holds the run's values of it: the domain, the key file, the participants, the
cyber phases, the deadline, the timeouts, the readers each topic has, and the controller parameters the
case gives (so that an MGC or an LC can be written without our libraries). Plain JSON floats are written
with repr, so every number reads back bit for bit.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from .names import (
    LINK,
    MGC,
    PCC_REPORTER,
    PLANT,
    TOPIC_DONE,
    TOPIC_EVENTS,
    TOPIC_FIELD_MEASUREMENT,
    TOPIC_LINK_STATUS,
    TOPIC_LOSS,
    TOPIC_MGC_COMMAND,
    TOPIC_MGC_MEASUREMENT,
    TOPIC_MGC_ROUND,
    TOPIC_SAMPLE,
    TOPIC_SETPOINT,
    TOPIC_STEP,
    expected_readers,
    lc_name,
    recorded_topics,
    topic_field_command,
)

CONTRACT_VERSION = "1.0"
CONTRACT_FORMAT = "mgncs-participant-contract/1"
CONTRACT_FILE = "contract.json"
AUTH_SCHEME = "mgncs-auth/2"  # auth.DOMAIN without its NUL


def role_topics(name: str, generators: list[str]) -> dict[str, dict[str, list[str]]]:
    """What a participant publishes and subscribes to (topic -> allowed senders for its subscriptions)."""
    if name == MGC:
        return {"publishes": [TOPIC_DONE, TOPIC_MGC_COMMAND, TOPIC_MGC_ROUND, TOPIC_EVENTS],
                "subscribes": {TOPIC_STEP: [PLANT], TOPIC_MGC_MEASUREMENT: [LINK], TOPIC_LOSS: [LINK]}}
    if name == PCC_REPORTER:
        return {"publishes": [TOPIC_DONE, TOPIC_FIELD_MEASUREMENT, TOPIC_EVENTS],
                "subscribes": {TOPIC_STEP: [PLANT], TOPIC_SAMPLE: [PLANT]}}
    if name == LINK:
        return {"publishes": [TOPIC_DONE, TOPIC_MGC_MEASUREMENT, TOPIC_LOSS, TOPIC_LINK_STATUS, TOPIC_EVENTS,
                              *[topic_field_command(g) for g in generators]],
                "subscribes": {TOPIC_STEP: [PLANT], TOPIC_FIELD_MEASUREMENT: [PCC_REPORTER, *map(lc_name, generators)],
                               TOPIC_MGC_COMMAND: [MGC]}}
    for g in generators:
        if name == lc_name(g):
            return {"publishes": [TOPIC_DONE, TOPIC_FIELD_MEASUREMENT, TOPIC_SETPOINT, TOPIC_EVENTS],
                    "subscribes": {TOPIC_STEP: [PLANT], TOPIC_SAMPLE: [PLANT], topic_field_command(g): [LINK],
                                   TOPIC_MGC_ROUND: [MGC], TOPIC_LOSS: [LINK]}}
    raise ValueError(f"{name!r} is not a participant (participants: {MGC}, {PCC_REPORTER}, {LINK}, "
                     f"{', '.join(map(lc_name, generators))})")


def controller_data(cfg) -> dict:
    """The case's controller parameters (with the scenario's mgc.pi gains, if any) as plain numbers."""
    from controllers.closed_loop import build_closed_loop

    params = build_closed_loop(cfg.scenario.case, cfg.scenario.loads).params
    if cfg.scenario.mgc_pi is not None:
        params = dataclasses.replace(params, **cfg.scenario.mgc_pi)
    out = {}
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        out[f.name] = [float(x) for x in v] if hasattr(v, "__len__") and not isinstance(v, str | tuple) else \
            list(v) if isinstance(v, tuple) else float(v)
    env = cfg.scenario.envelope
    out["envelope"] = {k: list(v) for k, v in dataclasses.asdict(env).items()}
    return out


def build_contract(cfg, domain_id: int, external: list[str], discovery_localhost: bool = True) -> dict:
    """The contract.json of a run (``cfg``: the RunConfig with its clock, timeouts and authentication)."""
    sc = cfg.scenario
    topics = dict(recorded_topics(cfg.generators))
    return {
        "format": CONTRACT_FORMAT, "contract": CONTRACT_VERSION,
        "scenario": sc.name, "duration_s": sc.duration_s,
        "clock": {"mode": cfg.clock.mode, "rate": cfg.clock.rate, "max_rate": cfg.clock.max_rate},
        "ros": {"domain_id": domain_id, "rmw_implementation": "rmw_fastrtps_cpp",
                "automatic_discovery_range": "LOCALHOST" if discovery_localhost else None},
        "auth": {"enabled": cfg.auth.enabled, "scheme": AUTH_SCHEME if cfg.auth.enabled else None,
                 "key_file": cfg.auth.key_file},
        "participants": list(cfg.participants), "external": list(external),
        "generators": list(cfg.generators), "sources": list(cfg.sources),
        "phases": [{"start_s": ph.start_s, "h_s": ph.h_s} for ph in sc.phases],
        "mgc_deadline_s": sc.mgc_deadline_s,
        "lc_timeout_s": None if math.isinf(cfg.lc_timeout_s) else cfg.lc_timeout_s,
        "perturbations": [{"at_s": p.at_s, "delta_f_pu": p.delta_f_pu, "delta_v_pu": p.delta_v_pu}
                          for p in sc.perturbations],
        "timeouts": cfg.timeouts.model_dump(),
        "topics": {t: {"type": ty, "readers": expected_readers(t, cfg)} for t, ty in topics.items()},
        "roles": {n: role_topics(n, cfg.generators) for n in cfg.participants},
        "controller": controller_data(cfg),
    }


def write_contract(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)
