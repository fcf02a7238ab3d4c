"""A ROS 2 node on a Zenoh session, as rmw_zenoh makes one: its tokens, publishers and subscriptions.

:class:`RosNode` declares the node's liveliness token and, per endpoint, the endpoint's token;
a :class:`RosPublisher` puts CDR with rmw_zenoh's attachment (a transient-local one through
zenoh-ext's advanced publisher, whose cache answers late joiners, as rmw_zenoh's does); a
subscription hands over the decoded messages of samples that carry an attachment (what
rmw_zenoh's subscriptions accept).  The formats are :mod:`platoon.io.ros2`'s.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh
import zenoh.ext

from platoon.errors import ControllerError
from platoon.io import ros2
from platoon.io.ros2 import STORE, Qos, attachment, cdr, endpoint_token, gid, node_token, topic_key
from platoon.io.ros2_view import QOS, TOPIC_TYPES, RosOut

__all__ = ["RosNode", "RosPublisher", "TwistInbox"]

log = logging.getLogger(__name__)


class RosPublisher:
    """One topic's publisher: :meth:`put` a message with its source time [ns]."""

    def __init__(self, node: RosNode, topic: str, msgtype: str, qos: Qos, entity: int) -> None:
        self.topic, self.msgtype, self.qos = topic, msgtype, qos
        self.key = topic_key(node.domain, topic, msgtype)
        self.token_key = endpoint_token(
            node.domain, node.zid, node.node_id, entity, "MP", node.namespace, node.name, topic, msgtype, qos
        )
        self.gid = gid(self.token_key)
        self.sequence = 0
        session = node.session
        if qos.transient_local:
            cache = zenoh.ext.CacheConfig(max_samples=qos.depth)
            self._pub: Any = zenoh.ext.declare_advanced_publisher(session, self.key, cache=cache)
        else:
            self._pub = session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK)
        self._token = session.liveliness().declare_token(self.token_key)

    @property
    def wanted(self) -> bool:
        """Whether anyone subscribes (a transient-local topic always is: its cache answers late joiners)."""
        return self.qos.transient_local or bool(self._pub.matching_status.matching)

    @property
    def zenoh(self) -> Any:
        """Its Zenoh publisher (``matching_status``: whether anyone subscribes)."""
        return self._pub

    def put(self, msg: Any, stamp_ns: int) -> None:
        """Publish ``msg`` (of this topic's type) stamped ``stamp_ns``."""
        self.sequence += 1
        self._pub.put(cdr(msg, self.msgtype), attachment=attachment(self.sequence, stamp_ns, self.gid))

    def close(self) -> None:
        """Undeclare the endpoint's token and its publisher."""
        for thing in (self._token, self._pub):
            try:
                thing.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare %s: %s", self.topic, exc)


class RosNode:
    """A ROS node ``namespace/name`` in ROS domain ``domain`` on a Zenoh ``session``."""

    def __init__(self, session: zenoh.Session, domain: int, name: str, namespace: str = "/") -> None:
        self.session, self.domain, self.name, self.namespace = session, domain, name, namespace
        self.zid = str(session.info.zid())
        self.node_id = 0
        self._entities = 0
        self.token_key = node_token(domain, self.zid, self.node_id, namespace, name)
        self._token = session.liveliness().declare_token(self.token_key)
        self.publishers: dict[str, RosPublisher] = {}
        self._decls: list[Any] = []

    def _entity(self) -> int:
        self._entities += 1
        return self._entities

    def publisher(self, topic: str, msgtype: str) -> RosPublisher:
        """The publisher of ``topic`` (declared on first use; its QoS the bridge's, :data:`QOS`)."""
        pub = self.publishers.get(topic)
        if pub is None:
            pub = self.publishers[topic] = RosPublisher(
                self, topic, msgtype, QOS.get(topic, Qos()), self._entity()
            )
        return pub

    def publish(self, out: Iterable[RosOut]) -> None:
        """Publish each message due (its topic's publisher declared on first use)."""
        for o in out:
            self.publisher(o.topic, o.msgtype).put(o.msg, o.stamp_ns)

    def listen(self, takes: dict[str, tuple[str, Callable[[Any, bytes], None]]]) -> None:
        """Call ``take(msg, attachment)`` with every sample of each topic (topic -> (type, take)).

        One subscription to the whole domain, dispatched by key: samples of several topics come in
        the order they reached this session (subscriptions of their own do not keep it: a Twist
        answering a ``/clock`` could be seen before that ``/clock``).  A subscription token per
        topic; samples without an attachment are dropped, as rmw_zenoh drops them.
        """
        by_key = {topic_key(self.domain, t, ty): (t, ty, take) for t, (ty, take) in takes.items()}
        for topic, (msgtype, _) in takes.items():
            token = endpoint_token(
                self.domain, self.zid, self.node_id, self._entity(), "MS", self.namespace, self.name, topic,
                msgtype, Qos(),
            )  # fmt: skip
            self._decls.append(self.session.liveliness().declare_token(token))

        def on_sample(sample: zenoh.Sample) -> None:
            hit = by_key.get(str(sample.key_expr))
            if hit is None or sample.attachment is None:
                return
            topic, msgtype, take = hit
            try:
                msg = STORE.deserialize_cdr(sample.payload.to_bytes(), msgtype)
            except Exception as exc:  # a peer's bad bytes: not ours to crash on
                log.warning("%s: undecodable sample (%s)", topic, exc)
                return
            take(msg, sample.attachment.to_bytes())

        self._decls.append(self.session.declare_subscriber(f"{self.domain}/**", on_sample))

    def wait_for_publisher(self, topic: str, msgtype: str, timeout: float) -> bool:
        """Wait until some ROS node publishes ``topic`` (its publisher's token); whether one did."""
        pattern = f"@ros2_lv/{self.domain}/*/*/*/MP/*/*/*/{ros2.mangle(topic)}/{ros2.dds_type(msgtype)}/**"
        sub = self.session.liveliness().declare_subscriber(
            pattern, zenoh.handlers.FifoChannel(64), history=True
        )
        deadline = time.monotonic() + timeout
        try:
            while time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is not None and sample.kind == zenoh.SampleKind.PUT:
                    return True
                if sample is None:
                    time.sleep(0.01)
            return False
        finally:
            sub.undeclare()

    def close(self) -> None:
        """Undeclare every endpoint and the node's token (the session stays open)."""
        for pub in self.publishers.values():
            pub.close()
        for thing in [*self._decls, self._token]:
            try:
                thing.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)


class TwistInbox:
    """What a ROS 2 controller commands one robot: each tick, the newest Twist since the tick before.

    Called with a tick's sim time ``t`` [s], it returns ``(linear.x, angular.z)`` of the newest
    ``/<robot>/cmd_vel`` received since the tick before took its own (waiting for one), or raises
    :class:`ControllerError` naming the robot after most of ``timeout`` wall seconds (the step's
    own timer, at ``timeout``, would say less).  In lockstep this is the newest Twist after the
    bridge's ``/clock`` of the tick: the world sends that clock only once the tick before was
    commanded, so the Twist that answers it always counts and the one of the tick before never
    does.  What a node has seen of the clock is not the measure: a ``/clock`` and the Twist
    answering it reach a node by two routes through the router and can pass each other there.
    """

    def __init__(self, node: RosNode, robot: str, timeout: float) -> None:
        self.robot, self.timeout = robot, timeout
        self._cond = threading.Condition()
        self._twist: tuple[float, float] | None = None
        self._received = 0  # Twists received so far
        self._taken = 0  # of them, those before the last tick took one
        node.listen({f"/{robot}/cmd_vel": (TOPIC_TYPES["/<robot>/cmd_vel"], self._on_twist)})

    def _on_twist(self, msg: Any, _attachment: bytes) -> None:
        with self._cond:
            self._twist = (float(msg.linear.x), float(msg.angular.z))
            self._received += 1
            self._cond.notify_all()

    def __call__(self, t: float, tick: int) -> tuple[float, float]:
        """The Twist for the tick at ``t`` (see the class)."""
        deadline = time.monotonic() + 0.95 * self.timeout
        with self._cond:
            while self._twist is None or self._received <= self._taken:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ControllerError(
                        f"{self.robot}: no Twist on /{self.robot}/cmd_vel for tick {tick} (t = {t:g} s) "
                        f"within controller.step_timeout = {self.timeout:g} s: is its ROS 2 controller up?",
                        robot=self.robot,
                        tick=tick,
                    )
                self._cond.wait(left)
            self._taken = self._received
            return self._twist
