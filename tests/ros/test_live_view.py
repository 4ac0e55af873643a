"""The live view (`mgncs run ... --foxglove`, `mgncs replay FILE --foxglove`): a WebSocket client speaking the
Foxglove protocol receives the PCC channel, counted against the run's own recording."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
import yaml

from microgrid_graph import mcap_reader
from microgrid_graph.live_channels import CH_PCC, channel_names

pytestmark = [pytest.mark.ros, pytest.mark.slow]
# The SDK (foxglove-sdk 0.30) speaks the protocol's current name; the app offers both, and so does this client.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01

SCENARIO = {  # the restoration cyber settings (as tests/ros/test_graph_realtime.py), 20 s
    "name": "restoration_20s", "description": "restoration cyber settings, 20 s, load pick-up at 8 s",
    "duration_s": 20, "seed": 7,
    "cyber": {"h_s": 0.43, "up": {"delay_s": 0.0},
              "down": {"delay_kind": "normal", "delay_s": 0.31, "delay_std_s": 0.031}, "reorder": "drop_stale"},
    "events": [{"at_s": 8, "event": "restore_671"}],
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FoxgloveClient(threading.Thread):
    """Connects (retrying until the server listens), subscribes to one channel as soon as it is
    advertised, and keeps every message-data frame of it: (log time ns, JSON payload). Tornado's
    WebSocket client (installed with dask.distributed) does the RFC 6455 part."""

    def __init__(self, port: int, topic: str, connect_timeout_s: float = 60.0):
        super().__init__(daemon=True)
        self.url, self.topic, self.connect_timeout_s = f"ws://127.0.0.1:{port}", topic, connect_timeout_s
        self.messages: list[tuple[int, dict]] = []
        self.advertised: dict[str, dict] = {}
        self.subprotocol: str | None = None
        self.subscribed_at: float | None = None
        self.error: str | None = None
        self._quit = threading.Event()

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception as exc:  # noqa: BLE001 - reported by the test
            self.error = f"{type(exc).__name__}: {exc}"

    async def _main(self) -> None:
        from tornado.websocket import websocket_connect

        t_end = time.monotonic() + self.connect_timeout_s
        while True:
            try:
                ws = await websocket_connect(self.url, subprotocols=SUBPROTOCOLS)
                break
            except OSError:
                if time.monotonic() > t_end or self._quit.is_set():
                    raise
                await asyncio.sleep(0.05)
        self.subprotocol = ws.selected_subprotocol
        sub_id = 1
        pending = None
        while not self._quit.is_set():
            # one read outstanding at a time, never cancelled (a cancelled read could lose its message)
            pending = pending or asyncio.ensure_future(ws.read_message())
            done, _ = await asyncio.wait([pending], timeout=0.2)
            if not done:
                continue
            m, pending = pending.result(), None
            if m is None:  # the server closed the connection (end of the run)
                return
            if isinstance(m, str):
                op = json.loads(m)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        self.advertised[ch["topic"]] = ch
                        if ch["topic"] == self.topic and self.subscribed_at is None:
                            await ws.write_message(json.dumps(
                                {"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": ch["id"]}]}))
                            self.subscribed_at = time.monotonic()
            elif m[0] == OP_MESSAGE_DATA:
                _, sid, t_ns = struct.unpack_from("<BIQ", m)
                if sid == sub_id:
                    self.messages.append((t_ns, json.loads(m[13:])))
        ws.close()

    def stop(self) -> None:
        self._quit.set()
        self.join(timeout=5)


def recorded_pcc(mcap) -> list[tuple[int, float, float]]:
    return [(int(m.msg.sample_index), float(m.msg.f_pcc_pu), float(m.msg.v_pcc_pu))
            for m in mcap_reader.iter_decoded(mcap, ["/plant/sample"])]


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    """One 20 s realtime x1 run with --foxglove and a client on the PCC channel (shared by the tests)."""
    import os

    from microgrid_graph.domain import acquire_domain_id, release_domain_id

    tmp = tmp_path_factory.mktemp("live")
    sc = tmp / "rt.yaml"
    sc.write_text(yaml.safe_dump(SCENARIO))
    out = tmp / "run"
    port = free_port()
    domain = acquire_domain_id("test_live_view")
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    client = FoxgloveClient(port, CH_PCC)
    client.start()
    t0 = time.monotonic()
    try:
        proc = subprocess.run([sys.executable, "-m", "analysis.cli", "run", str(sc), "--out", str(out),
                               "--clock", "realtime", "--rate", "1.0", "--domain-id", str(domain), "--no-plot",
                               "--foxglove", str(port)], env=env, capture_output=True, text=True, timeout=120)
    finally:
        client.stop()
        release_domain_id(domain)
    return {"proc": proc, "client": client, "out": out, "port": port, "wall_s": time.monotonic() - t0}


def test_live_view_streams_pcc_of_realtime_run(realtime_run, capsys):
    proc, client, out = realtime_run["proc"], realtime_run["client"], realtime_run["out"]
    assert proc.returncode == 0, f"exit status {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    assert client.error is None, client.error
    assert client.subprotocol in SUBPROTOCOLS
    # every channel of the live view was advertised, each with a JSON schema
    gens = json.loads((out / "run_config.json").read_text())["generators"]
    assert set(channel_names(gens)) <= set(client.advertised)
    for name in channel_names(gens):
        ch = client.advertised[name]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema", ch
        assert json.loads(ch["schema"])["type"] == "object"
    rec = recorded_pcc(out / "run.mcap")
    assert len(rec) >= 40, f"{len(rec)} samples recorded in a 20 s run at h = 0.43 s"
    got = {msg["sample_index"]: (t_ns, msg) for t_ns, msg in client.messages}
    assert len(got) == len(client.messages), "a sample was streamed twice"
    by_k = {k: (f, v) for k, f, v in rec}
    # what was received is what the plant published: same values, log time = the sample's simulation time
    for k, (t_ns, msg) in got.items():
        assert k in by_k, f"sample {k} streamed but not recorded"
        assert (msg["f_pcc_pu"], msg["v_pcc_pu"]) == by_k[k]
        assert t_ns == round(msg["time_s"] * 1e9)
    share = len(set(got) & set(by_k)) / len(by_k)
    view = json.loads((out / "nodes" / "live_view.json").read_text())
    with capsys.disabled():
        print(f"\n[live view, realtime x1 20 s] received {len(got)} of {len(by_k)} recorded PCC samples "
              f"({100 * share:.1f} %) over {client.subprotocol}; live view node received {view['received']}; "
              f"run wall {realtime_run['wall_s']:.1f} s")
    assert share >= 0.95


def test_replay_foxglove_streams_every_sample(realtime_run, tmp_path):
    mcap = realtime_run["out"] / "run.mcap"
    rec = recorded_pcc(mcap)
    port = free_port()
    client = FoxgloveClient(port, CH_PCC, connect_timeout_s=30)
    client.start()
    try:
        # --wait-subscribers 1: the replay starts once the client has subscribed, so nothing is missed
        proc = subprocess.run([sys.executable, "-m", "analysis.cli", "replay", str(mcap), "--rate", "20", "--foxglove",
                               str(port), "--wait-subscribers", "1", "--json"], capture_output=True, text=True,
                              timeout=60)
    finally:
        client.stop()
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    assert client.error is None, client.error
    got = [(msg["sample_index"], msg["f_pcc_pu"], msg["v_pcc_pu"]) for _, msg in client.messages]
    assert sorted(got) == sorted(rec)  # all, exactly the recorded values
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["logged"][CH_PCC] == len(rec)


@pytest.mark.parametrize("cmd, port, why", [("run", "70000", "1..65535"), ("replay", "x", "integer")])
def test_bad_port_number(tmp_path, cmd, port, why):
    args = ["run", "restoration", "--out", str(tmp_path / "o")] if cmd == "run" else \
        ["replay", str(tmp_path / "x.mcap")]
    p = subprocess.run([sys.executable, "-m", "analysis.cli", *args, "--foxglove", port], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert f"--foxglove {port}" in p.stderr and why in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()


def test_port_in_use(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "analysis.cli", "run", "restoration", "--out", str(tmp_path / "o"),
                            "--foxglove", str(port)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert f"--foxglove {port}" in p.stderr and "in use" in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()
