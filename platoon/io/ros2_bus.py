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
from collections.abc import Callable
from typing import Any

import zenoh
import zenoh.ext

from platoon.errors import ControllerError
from platoon.io.ros2 import STORE, Qos, attachment, cdr, endpoint_token, gid, node_token, topic_key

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

    def publisher(self, topic: str, msgtype: str, qos: Qos | None = None) -> RosPublisher:
        """The publisher of ``topic`` (declared on first use)."""
        pub = self.publishers.get(topic)
        if pub is None:
            pub = self.publishers[topic] = RosPublisher(self, topic, msgtype, qos or Qos(), self._entity())
        return pub

    def subscribe(
        self, topic: str, msgtype: str, take: Callable[[Any, bytes], None], qos: Qos | None = None
    ) -> None:
        """Call ``take(msg, attachment)`` with every sample of ``topic`` that has an attachment."""
        token = endpoint_token(
            self.domain,
            self.zid,
            self.node_id,
            self._entity(),
            "MS",
            self.namespace,
            self.name,
            topic,
            msgtype,
            qos or Qos(),
        )

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.attachment is None:
                return  # what rmw_zenoh drops too
            try:
                msg = STORE.deserialize_cdr(sample.payload.to_bytes(), msgtype)
            except Exception as exc:  # a peer's bad bytes: not ours to crash on
                log.warning("%s: undecodable sample (%s)", topic, exc)
                return
            take(msg, sample.attachment.to_bytes())

        self._decls.append(self.session.declare_subscriber(topic_key(self.domain, topic, msgtype), on_sample))
        self._decls.append(self.session.liveliness().declare_token(token))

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
    """What a ROS 2 controller commands one robot: each tick, the newest Twist after the tick's ``/clock``.

    Called with a tick's sim time ``t`` [s], it returns ``(linear.x, angular.z)`` of the newest
    ``/<robot>/cmd_vel`` received after the bridge's ``/clock`` of that tick (waiting for both),
    or raises :class:`ControllerError` naming the robot after most of ``timeout`` wall seconds
    (the step's own timer, at ``timeout``, would say less).
    """

    def __init__(self, node: RosNode, robot: str, timeout: float) -> None:
        self.robot, self.timeout = robot, timeout
        self._cond = threading.Condition()
        self._clock = -1  # the newest /clock [ns]
        self._twist: tuple[float, float] | None = None
        self._twist_after = -1  # the /clock [ns] the newest Twist came after
        node.subscribe("/clock", "rosgraph_msgs/msg/Clock", self._on_clock)
        node.subscribe(f"/{robot}/cmd_vel", "geometry_msgs/msg/Twist", self._on_twist)

    def _on_clock(self, msg: Any, _attachment: bytes) -> None:
        with self._cond:
            self._clock = max(self._clock, msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)
            self._cond.notify_all()

    def _on_twist(self, msg: Any, _attachment: bytes) -> None:
        with self._cond:
            self._twist, self._twist_after = (float(msg.linear.x), float(msg.angular.z)), self._clock
            self._cond.notify_all()

    def __call__(self, t: float, tick: int) -> tuple[float, float]:
        """The Twist for the tick at ``t`` (see the class)."""
        want = int(round(t * 1e9))
        deadline = time.monotonic() + 0.95 * self.timeout
        with self._cond:
            while self._twist is None or self._twist_after < want:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ControllerError(
                        f"{self.robot}: no Twist on /{self.robot}/cmd_vel after /clock of tick {tick} "
                        f"(controller.step_timeout = {self.timeout:g} s): is its ROS 2 controller up?",
                        robot=self.robot,
                        tick=tick,
                    )
                self._cond.wait(left)
            return self._twist
