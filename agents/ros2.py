"""The ROS 2 bridge: the run as rmw_zenoh's ROS topics, on the run's own router (``run.ros2``).

It only listens to the run (a run is the same bytes with and without it) and publishes, in sim
time, what :class:`platoon.io.ros2_view.RosView` makes due: ``/clock``, ``/tf`` and every
robot's pose, odometry and wheels each tick, ``/tf_static`` once (transient local), the camera's
frames as delivered, the followers' plans, the scene for RViz2; with the node's and every
endpoint's liveliness token, so ``ros2 node list`` and ``ros2 topic list`` see them.  The world
waits for it before the first tick (a ROS tool sees every tick of a lockstep run).
"""

from __future__ import annotations

import logging
from typing import Any

from agents.common import NodeContext
from platoon.config import Config
from platoon.control.registry import build as build_controller
from platoon.errors import ControllerError
from platoon.io.messages import Keys, decode
from platoon.io.ros2_bus import RosNode, TwistInbox
from platoon.io.ros2_view import TOPIC_TYPES, RosView

__all__ = ["bridge", "driven", "main"]

log = logging.getLogger("agents.ros2")

#: the bridge's ROS node name (namespace ``/``)
NODE_NAME = "platoon"


def bridge(cfg: Config, bus: Any, keys: Keys, node: RosNode) -> int:
    """Publish the run on ``node`` until the world says done; returns 0."""
    view = RosView.for_config(cfg.to_dict())  # as a recording of the run would give it
    root = len(keys.root) + 1
    # One subscription to the whole run, as the recorder's: its samples in the order they were put
    # (a pose of the tick before the tick's clock), which subscriptions of their own do not keep.
    sub = bus.subscribe(keys.all, size=1 << 20)
    for topic, msgtype in view.topics.items():  # every endpoint's token before the first tick
        node.publisher(topic, msgtype)
    # A topic no one hears is not made: with no ROS tool listening the bridge costs little.
    view.wants = lambda topic: topic not in node.publishers or node.publishers[topic].wanted
    node.publish(view.start())
    bus.ready()
    while True:
        key, payload = sub.recv()
        what = key[root:]
        if not (RosView.takes(what) or what == "world/done"):
            continue  # the rest of the run is not the bridge's to decode
        try:
            msg = decode(payload)
        except ValueError:
            continue
        node.publish(view.take(what, msg))
        if what == "world/done":
            return 0


def main(ctx: NodeContext) -> int:
    """The bridge: a ROS node ``/platoon`` on the node's own session, in domain ``run.ros2``."""
    with ctx.bus("ros2", timestamped=True) as bus:
        # The processes engine's bus (the local engine refuses run.ros2): its Zenoh session.
        node = RosNode(bus.session, ctx.cfg.run.ros2, NODE_NAME)  # type: ignore[attr-defined]
        try:
            return bridge(ctx.cfg, bus, ctx.keys, node)
        finally:
            node.close()


def driven(cfg: Config, bus: Any, robot: str) -> tuple[Any, RosNode]:
    """The controller of ``robot`` driven from ROS 2 (``controller.kind = "ros2"``) and its ROS node.

    The node ``/platoon_<robot>`` subscribes to ``/<robot>/cmd_vel`` on the controller node's own
    session (its token, so ``ros2 topic info`` shows the subscriber); it first waits for a ROS
    publisher of that topic (the run begins with it).
    """
    node = RosNode(bus.session, cfg.run.ros2, f"platoon_{robot}")
    # The run begins once the robot's ROS controller is up: the world waits for this node's token.
    topic = f"/{robot}/cmd_vel"
    log.info("%s: waiting for a ROS 2 publisher of %s", robot, topic)
    if not node.wait_for_publisher(topic, TOPIC_TYPES["/<robot>/cmd_vel"], 0.9 * cfg.run.startup_timeout):
        node.close()
        raise ControllerError(
            f'{robot}: no ROS 2 node publishes {topic} (controller.kind = "ros2") within run.startup_timeout '
            f"= {cfg.run.startup_timeout:g} s",
            robot=robot,
        )
    ctrl = build_controller(cfg, robot)
    timeout = cfg.for_robot(robot).controller.step_timeout
    ctrl.source = TwistInbox(node, robot, timeout)  # type: ignore[attr-defined]
    return ctrl, node
