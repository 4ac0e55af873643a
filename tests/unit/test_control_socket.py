"""The run's control socket (microgrid_graph.control_socket) without ROS: requests reach the node's thread,
replies come back, a long run directory works, a request the node does not take in time is withdrawn."""

from __future__ import annotations

import stat
import threading
import time

import pytest

from microgrid_graph.control_socket import ControlClient, ControlError, ControlServer, socket_path


def _serve(server, handler, stop):
    while not stop.is_set():
        server.serve_pending(handler)
        time.sleep(0.005)


@pytest.fixture
def served(tmp_path):
    """A server in tmp_path answered by a 'node thread' with a parameter table."""
    params = {"cyber_link": {"down.delay_s": 0.31}}
    seen = []

    def handler(req):
        seen.append((threading.current_thread().name, req))
        if req["op"] == "get":
            return {"ok": True, "values": {n: params["cyber_link"][n] for n in req["names"]}}
        if req["op"] == "set":
            params["cyber_link"].update(req["values"])
            return {"ok": True, "successful": True, "reason": ""}
        if req["op"] == "sim_time":
            return {"ok": True, "sim_time_s": 12.5}
        raise ValueError(f"unknown op {req['op']!r}")

    server = ControlServer(socket_path(tmp_path))
    stop = threading.Event()
    th = threading.Thread(target=_serve, args=(server, handler, stop), name="node")
    th.start()
    yield tmp_path, params, seen
    stop.set()
    th.join()
    server.close()


def test_roundtrip_on_the_node_thread(served):
    run_dir, params, seen = served
    c = ControlClient(run_dir)
    assert c.param_get("/cyber_link", ["down.delay_s"]) == {"down.delay_s": 0.31}
    assert c.param_set("cyber_link", {"down.delay_s": 0.5, "down.jitter_s": float("nan")}) == (True, "")
    assert params["cyber_link"]["down.delay_s"] == 0.5
    assert params["cyber_link"]["down.jitter_s"] != params["cyber_link"]["down.jitter_s"]  # NaN passed as NaN
    assert c.sim_time() == 12.5
    assert {name for name, _ in seen} == {"node"}
    assert stat.S_IMODE(socket_path(run_dir).stat().st_mode) == 0o600


def test_handler_error_is_a_reply_and_other_nodes_refused(served):
    run_dir, _, _ = served
    c = ControlClient(run_dir)
    with pytest.raises(ControlError, match="ValueError: unknown op 'nope'"):
        c.request({"op": "nope"})
    with pytest.raises(ControlError, match="serves /cyber_link only"):
        c.param_get("mgc", ["x"])
    assert c.sim_time() == 12.5  # the server still answers


def test_long_run_directory(tmp_path):
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    deep.mkdir(parents=True)
    assert len(str(socket_path(deep))) > 108
    server = ControlServer(socket_path(deep))
    stop = threading.Event()
    th = threading.Thread(target=_serve, args=(server, lambda r: {"ok": True, "sim_time_s": 1.0}, stop))
    th.start()
    try:
        assert ControlClient(deep).sim_time() == 1.0
    finally:
        stop.set()
        th.join()
        server.close()
    assert not socket_path(deep).exists()


def test_request_not_taken_in_time_is_withdrawn(tmp_path):
    server = ControlServer(socket_path(tmp_path), timeout_s=0.3)
    calls = []
    try:
        with pytest.raises(ControlError, match="did not take the request within 0.3 s"):
            ControlClient(tmp_path).request({"op": "set", "values": {"a": 1.0}}, timeout=5.0)
        # the node's thread comes round later: the withdrawn request is not applied
        assert server.serve_pending(lambda r: calls.append(r) or {"ok": True}) == 0
        assert calls == []
    finally:
        server.close()


def test_no_socket_is_a_clear_error(tmp_path):
    with pytest.raises(ControlError, match="no control socket"):
        ControlClient(tmp_path)
    # a socket left behind by a killed node: refused, named
    server = ControlServer(socket_path(tmp_path))
    server._sock.close()  # noqa: SLF001 - the node died without unlinking it
    with pytest.raises(ControlError, match="is the run going"):
        ControlClient(tmp_path).sim_time()
    socket_path(tmp_path).unlink()
