"""The run's local control socket: `mgncs inject --run DIR` talks to the cyber link through
``DIR/control.sock`` (a Unix socket, mode 0600) instead of joining the DDS domain.

Why not the parameter services: a process that joins the domain as a new participant and leaves it again
stalled the graph's DDS traffic (every participant reacts to the newcomer: reports and setpoints in flight
waited 0.1-0.28 s in the shared-memory transport while the graph's processes slept; docs/ros_graph.md,
"Cyber link parameters and fault injection"). The socket adds no participant, and the request is served on the
cyber link's own executor thread between two turns, exactly where a parameter service call was served, by the
same ``set_parameters_atomically`` (same validation, same /run/events and /parameter_events).

One request per connection, one JSON line each way:
  {"op": "get", "names": [...]}         -> {"ok": true, "values": {name: value}}
  {"op": "set", "values": {name: v}}    -> {"ok": true, "successful": bool, "reason": str}
  {"op": "sim_time"}                    -> {"ok": true, "sim_time_s": t}
  anything wrong                        -> {"ok": false, "error": "..."}
"""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
from pathlib import Path

SOCKET_NAME = "control.sock"
MAX_REQUEST_BYTES = 64 * 1024
# sun_path holds 108 bytes with its NUL; a longer path is reached through the directory's descriptor
_SUN_PATH_MAX = 107


class ControlError(RuntimeError):
    pass


def socket_path(run_dir) -> Path:
    return Path(run_dir) / SOCKET_NAME


class _ShortPath:
    """A path for bind/connect that fits in sun_path: the path itself, or /proc/self/fd/N/NAME through an
    O_PATH descriptor of its directory (pytest's and users' run directories can be longer than 107 bytes)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.fd = None

    def __enter__(self) -> str:
        s = str(self.path)
        if len(s.encode()) <= _SUN_PATH_MAX:
            return s
        self.fd = os.open(self.path.parent, os.O_PATH | os.O_DIRECTORY)
        return f"/proc/self/fd/{self.fd}/{self.path.name}"

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)


class ControlServer:
    """Accepts requests on a thread (it only reads and writes the socket) and hands them to the node's
    thread: ``serve_pending(handler)`` answers every queued request with ``handler(request) -> reply``."""

    def __init__(self, path: Path, timeout_s: float = 10.0):
        self.path = Path(path)
        self.timeout_s = timeout_s
        self._queue: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self.path.unlink(missing_ok=True)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)  # 0600: whoever can write the socket can change the run, like run.key
        try:
            with _ShortPath(self.path) as p:
                self._sock.bind(p)
        finally:
            os.umask(old)
        self._sock.listen(4)
        self._thread = threading.Thread(target=self._accept_loop, name="mgncs-control", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return  # closed
            try:
                conn.settimeout(self.timeout_s)
                req = _read_line(conn)
                try:
                    request = json.loads(req)
                    if not isinstance(request, dict):
                        raise ValueError("a request is a JSON object")
                except ValueError as exc:
                    reply = {"ok": False, "error": f"bad request: {exc}"}
                else:
                    done = threading.Event()
                    slot = {"request": request, "done": done}
                    self._queue.put(slot)
                    done.wait(self.timeout_s)
                    with self._lock:
                        # a request not taken in time is withdrawn: what the client is told is what happened
                        served = slot.get("taken", False)
                        slot["withdrawn"] = not served
                    if served:
                        done.wait()
                        reply = slot["reply"]
                    else:
                        reply = {"ok": False, "error": f"the node did not take the request within {self.timeout_s:g} s"}
                conn.sendall((json.dumps(reply) + "\n").encode())
            except OSError:
                pass  # the client went away; nothing to answer
            finally:
                conn.close()

    def serve_pending(self, handler) -> int:
        """On the node's thread: answer the queued requests. Returns how many."""
        n = 0
        while True:
            try:
                slot = self._queue.get_nowait()
            except queue.Empty:
                return n
            with self._lock:
                if slot.get("withdrawn"):
                    continue
                slot["taken"] = True
            try:
                slot["reply"] = handler(slot["request"])
            except Exception as exc:  # noqa: BLE001 - a bad request must not end the node
                slot["reply"] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            slot["done"].set()
            n += 1

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        self.path.unlink(missing_ok=True)


def _read_line(conn) -> str:
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = conn.recv(4096)
        if not chunk:
            break
        buf += chunk
        if len(buf) > MAX_REQUEST_BYTES:
            raise OSError("request too long")
    return buf.decode(errors="replace")


class ControlClient:
    """``GraphClient``'s param_get / param_set / sim_time for the cyber link, over the run's control socket
    (what ``client.inject`` needs). The context manager does nothing: every request is its own connection."""

    def __init__(self, run_dir, timeout_s: float = 5.0):
        self.path = socket_path(run_dir)
        self.timeout_s = timeout_s
        if not self.path.exists():
            raise ControlError(f"{self.path}: no control socket (is the run going? its cyber link serves it)")
        self.domain_id = _domain_of(Path(run_dir))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def request(self, request: dict, timeout: float | None = None) -> dict:
        timeout = self.timeout_s if timeout is None else timeout
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(timeout)
        try:
            with _ShortPath(self.path) as p:
                s.connect(p)
            s.sendall((json.dumps(request) + "\n").encode())
            line = _read_line(s)
        except (OSError, TimeoutError) as exc:
            raise ControlError(f"{self.path}: {exc.strerror or exc} (is the run going?)") from None
        finally:
            s.close()
        try:
            reply = json.loads(line)
        except ValueError:
            raise ControlError(f"{self.path}: no answer") from None
        if not reply.get("ok"):
            raise ControlError(f"{self.path}: {reply.get('error', 'refused')}")
        return reply

    def param_get(self, node_name: str, names: list[str], timeout: float = 5.0) -> dict:
        _only_link(node_name)
        return self.request({"op": "get", "names": list(names)}, timeout)["values"]

    def param_set(self, node_name: str, values: dict, timeout: float = 5.0, atomic: bool = True) -> tuple[bool, str]:
        _only_link(node_name)
        r = self.request({"op": "set", "values": values}, timeout)
        return bool(r["successful"]), str(r["reason"])

    def sim_time(self, timeout: float = 5.0) -> float:
        return float(self.request({"op": "sim_time"}, timeout)["sim_time_s"])


def _only_link(node_name: str) -> None:
    from .names import LINK

    if node_name.lstrip("/") != LINK:
        raise ControlError(f"the control socket serves /{LINK} only (got --node {node_name})")


def _domain_of(run_dir: Path) -> int | None:
    try:
        return int(json.loads((run_dir / "run.json").read_text())["domain_id"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
