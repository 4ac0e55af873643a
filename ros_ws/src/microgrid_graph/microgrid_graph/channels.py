"""A node's authenticated publishers and guarded subscriptions.

Every message a node takes from the graph passes three gates before its callback sees it: the MAC and
the replay window (``auth.Verifier``), the sender allow-list of the topic, and a content check (finite
values, known names, consistent lengths, see ``checks``). A message that fails a gate is dropped, counted
by reason, and reported on /run/events (the first few of each kind, then every EVENT_EVERY-th, so a flood
cannot flood the recorder). Whatever a callback still raises is caught and counted as ``callback_error``:
no message can take a node down.
"""

from __future__ import annotations

from collections import Counter

from .auth import Signer, Verifier, load_key_file
from .names import TOPIC_EVENTS
from .qos import protocol_qos

EVENT_FIRST = 5       # rejections of one (topic, reason) reported one by one
EVENT_EVERY = 1000    # then one report per this many


class Channels:
    def __init__(self, gnode):
        from microgrid_interfaces.msg import RunEvent

        self._RunEvent = RunEvent
        self.gnode = gnode
        auth = gnode.cfg.auth
        self.enabled = auth.enabled
        key = None
        if auth.enabled:
            try:
                key = load_key_file(auth.key_file, on_insecure=gnode.log.warning)
            except Exception as exc:  # noqa: BLE001 - any unreadable key file ends the node with its reason
                raise SystemExit(f"{gnode.name}: auth.key_file: {exc}") from None
        self.signer = Signer(gnode.name, key, enabled=auth.enabled)
        self.verifier = Verifier(key, enabled=auth.enabled)
        self.rejected: Counter[tuple[str, str]] = Counter()   # (topic, reason) -> count
        self.pub_events = gnode.node.create_publisher(RunEvent, TOPIC_EVENTS, protocol_qos())

    # --- sending -----------------------------------------------------------------------------------
    def publisher(self, msg_type, topic: str, qos):
        pub = self.gnode.node.create_publisher(msg_type, topic, qos)
        if not hasattr(msg_type, "get_fields_and_field_types") or "auth" not in msg_type.get_fields_and_field_types():
            return pub
        return _SignedPublisher(pub, self.signer, msg_type)

    # --- receiving ---------------------------------------------------------------------------------
    def subscription(self, msg_type, topic: str, callback, qos, senders=None, check=None):
        """``callback(msg)`` for every message that passes: authenticated (if on), sent by one of
        ``senders`` (names; None: any), and for which ``check(msg)`` returns None (else the reason)."""
        decode = _decoder(msg_type)
        allowed = None if senders is None else frozenset(senders)
        # the MAC covers the name on the wire, as the publisher signs it: with a remapping (a networked run's
        # /mg2/plant/sample for /plant/sample) that is the resolved name; without, the same string
        wire = self.gnode.node.resolve_topic_name(topic)

        def on_raw(data: bytes) -> None:
            msg, reason = self.verifier.verify(wire, bytes(data), decode)
            if reason is None and allowed is not None and msg.auth.sender_id not in allowed:
                reason = "unknown_sender"
            if reason is None and check is not None:
                try:
                    bad = check(msg)
                except Exception as exc:  # noqa: BLE001 - a check that trips over a value is a rejection
                    bad = f"unreadable ({type(exc).__name__})"
                if bad:
                    reason = f"invalid: {bad}"
            if reason is not None:
                self.reject(topic, reason, msg)
                return
            try:
                callback(msg)
            except Exception as exc:  # noqa: BLE001 - the last guard: no message may end the node
                self.reject(topic, "callback_error", msg, f"{type(exc).__name__}: {exc}")

        return self.gnode.node.create_subscription(msg_type, topic, on_raw, qos, raw=True)

    def reject(self, topic: str, reason: str, msg=None, detail: str = "") -> None:
        kind = reason.split(":", 1)[0]
        self.rejected[topic, kind] += 1
        n = self.rejected[topic, kind]
        if n <= EVENT_FIRST or n % EVENT_EVERY == 0:
            who = "" if msg is None else f" from {msg.auth.sender_id!r}"
            text = f"{topic}{who}: {reason}{f' ({detail})' if detail else ''} [{n} so far]"
            self.gnode.log.warning(f"rejected {text}")
            try:
                self.pub_events.publish(self._RunEvent(time_s=float(self.gnode.clock.now()),
                                                       source=self.gnode.event_source, kind="rejected", name=kind,
                                                       detail=text[:400]))
            except Exception:  # noqa: BLE001 - reporting must not fail the node (context shutting down)
                pass

    def summary(self) -> dict:
        by_reason: Counter[str] = Counter()
        for (_, reason), n in self.rejected.items():
            by_reason[reason] += n
        return {"authentication": "on" if self.enabled else "off", "accepted": self.verifier.accepted,
                "rejected": sum(by_reason.values()), "rejected_by_reason": dict(sorted(by_reason.items())),
                "rejected_by_topic": {f"{t} {r}": n for (t, r), n in sorted(self.rejected.items())}}


def _decoder(msg_type):
    """bytes -> message of ``msg_type`` (rclpy's public deserializer, without a keyword call per message)."""
    from rclpy.serialization import deserialize_message

    def decode(data: bytes):
        return deserialize_message(data, msg_type)

    return decode


class _SignedPublisher:
    """publish(msg): fill its Auth, serialize, sign, publish the bytes."""

    def __init__(self, pub, signer: Signer, msg_type):
        from rclpy.serialization import serialize_message

        self.pub, self.signer, self.msg_type = pub, signer, msg_type
        self._serialize = serialize_message
        self.topic_name = pub.topic_name

    def publish(self, msg) -> None:
        if type(msg) is not self.msg_type:
            raise TypeError(f"{self.topic_name}: expected {self.msg_type.__name__}, got {type(msg).__name__}")
        self.signer.fill(msg.auth)
        self.pub.publish(self.signer.sign(self.topic_name, self._serialize(msg)))

    def get_subscription_count(self) -> int:
        return self.pub.get_subscription_count()
