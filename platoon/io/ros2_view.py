"""A run as ROS 2 topics: what the bridge publishes live and what a rosbag2 export writes.

:class:`RosView` takes a run's messages in the order they came (live, or from a recording) and
gives the ROS messages they make due, each as a :class:`RosOut` (topic, type, message, sim time):

=============================  =============================  ==========================================
topic                          type                           when, from what
=============================  =============================  ==========================================
``/clock``                     rosgraph_msgs/msg/Clock        every tick (``clock``)
``/tf``                        tf2_msgs/msg/TFMessage         every tick: ``world`` -> ``<robot>/base_link``,
                                                              ground truth at the tick
``/tf_static``                 tf2_msgs/msg/TFMessage         once (transient local): ``world`` ->
                                                              ``field`` and ``obstacle_<i>``
``/<robot>/pose``              geometry_msgs/msg/PoseStamped  every tick, ground truth
``/<robot>/odom``              nav_msgs/msg/Odometry          every tick: ground truth, the twist of the
                                                              wheel speeds commanded (clipped)
``/<robot>/wheels``            sensor_msgs/msg/JointState     every tick: left and right wheel speed
``/<robot>/camera_pose``       geometry_msgs/msg/PoseStamped  every camera frame delivered (its capture
                                                              time)
``/<robot>/plan``              nav_msgs/msg/Path              a follower's every MPC decision: its
                                                              predicted path
``/platoon/scene``             visualization_msgs/msg/        every tick: robots, d_safe circles,
                               MarkerArray                    obstacles
=============================  =============================  ==========================================

Ground truth (``/tf``, ``/<robot>/pose``, ``/odom``) is for viewing: a controller driven from
ROS gets what a platoon controller gets, ``/<robot>/camera_pose``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from platoon.io.ros2 import Qos, make, stamp, yaw_quaternion
from platoon.problem.chain import robot_names
from platoon.problem.model import unicycle_rates
from platoon.problem.obstacles import Obstacle, obstacles_from

__all__ = ["RosOut", "RosView", "TOPIC_TYPES", "run_topics", "QOS"]

#: Every topic's type (robots' topics with ``<robot>`` for the robot's name).
TOPIC_TYPES = {
    "/clock": "rosgraph_msgs/msg/Clock",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/platoon/scene": "visualization_msgs/msg/MarkerArray",
    "/<robot>/pose": "geometry_msgs/msg/PoseStamped",
    "/<robot>/odom": "nav_msgs/msg/Odometry",
    "/<robot>/wheels": "sensor_msgs/msg/JointState",
    "/<robot>/camera_pose": "geometry_msgs/msg/PoseStamped",
    "/<robot>/plan": "nav_msgs/msg/Path",
    "/<robot>/cmd_vel": "geometry_msgs/msg/Twist",
}
#: Endpoints' QoS where it is not the default (``/tf_static``: transient local, as tf2 has it).
QOS = {"/tf_static": Qos(depth=1, transient_local=True)}
#: visualization_msgs/Marker's shapes
_CUBE, _CYLINDER = 1, 3


def run_topics(robots: Iterable[str]) -> dict[str, str]:
    """Every topic the bridge publishes for a run of ``robots`` (the leader first) -> its type."""
    names = list(robots)
    out = {t: ty for t, ty in TOPIC_TYPES.items() if "<robot>" not in t}
    for r in names:
        for t, ty in TOPIC_TYPES.items():
            if "<robot>" in t and not t.endswith("/cmd_vel") and (r != names[0] or not t.endswith("/plan")):
                out[t.replace("<robot>", r)] = ty
    return out


@dataclass(frozen=True)
class RosOut:
    """One ROS message due: its topic, type, the message (rosbags' class) and its sim time [s]."""

    topic: str
    msgtype: str
    msg: Any
    t: float

    @property
    def stamp_ns(self) -> int:
        """Its time as integer nanoseconds."""
        return int(round(self.t * 1e9))


def _is_pose(p: Any) -> bool:
    """Whether ``p`` is a pose with numbers (a broken frame may hold nulls: nothing a ROS pose can say)."""
    return isinstance(p, dict) and all(isinstance(p.get(k), (int, float)) for k in ("t", "x", "y", "theta"))


def _header(t: float, frame: str) -> Any:
    return make("std_msgs/msg/Header", stamp=stamp(t), frame_id=frame)


def _pose(x: float, y: float, theta: float) -> Any:
    return make(
        "geometry_msgs/msg/Pose",
        position=make("geometry_msgs/msg/Point", x=x, y=y),
        orientation=yaw_quaternion(theta),
    )


def _transform(t: float, parent: str, child: str, x: float, y: float, theta: float) -> Any:
    tr = make(
        "geometry_msgs/msg/Transform",
        translation=make("geometry_msgs/msg/Vector3", x=x, y=y),
        rotation=yaw_quaternion(theta),
    )
    return make(
        "geometry_msgs/msg/TransformStamped", header=_header(t, parent), child_frame_id=child, transform=tr
    )


def _color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return make("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)


class RosView:
    """The ROS messages of a run, fed its messages in order (see the module's table).

    Parameters
    ----------
    robots : list of str
        Every robot, the leader first.
    wheels : dict of str -> (r [m], l [m], omega_max [rad/s])
        Each robot's wheel radius, track and wheel-speed limit.
    Ts : float
        Control period [s] (a plan's poses are Ts apart).
    d_safe, robot_radius : float
        [m], for the scene's circles.
    obstacles : list of Obstacle
    """

    def __init__(
        self,
        robots: list[str],
        wheels: dict[str, tuple[float, float, float]],
        Ts: float,
        d_safe: float,
        robot_radius: float,
        obstacles: Iterable[Obstacle] = (),
    ) -> None:
        self.robots, self.wheels, self.Ts = list(robots), dict(wheels), Ts
        self.d_safe, self.radius, self.obstacles = d_safe, robot_radius, list(obstacles)
        self.truth: dict[str, tuple[float, float, float]] = {}
        self.commands: dict[str, tuple[float, float]] = {}
        self._looks: dict[str, Any] | None = None
        #: whether a topic has anyone to hear it (a live bridge: its publisher's matching status);
        #: the messages of one that has not are not made (ground truth and commands still kept)
        self.wants: Callable[[str], bool] = lambda topic: True

    @classmethod
    def for_config(cls, cfg: dict[str, Any]) -> RosView:
        """The view of a run's config (the nested dict a recording's metadata holds).

        Each robot's wheels are its own ``[robots.<name>.robot]`` over ``[robot]``.
        """
        names = robot_names(int(cfg.get("platoon", {}).get("followers", 1)))
        base, per = cfg.get("robot", {}), cfg.get("robots", {})
        wheels = {}
        for r in names:
            own = {**base, **per.get(r, {}).get("robot", {})}
            wheels[r] = (float(own["r"]), float(own["l"]), float(own["omega_max"]))
        mpc, world = cfg.get("mpc", {}), cfg.get("world", {})
        obstacles = obstacles_from(world.get("obstacles", []), "world.obstacles", "the run's config")
        radius = float(world.get("robot_radius", 0.035))
        return cls(names, wheels, float(mpc["Ts"]), float(mpc["d_safe"]), radius, obstacles)

    @property
    def topics(self) -> dict[str, str]:
        """Every topic this run's view can make -> its type."""
        return run_topics(self.robots)

    @staticmethod
    def takes(what: str) -> bool:
        """Whether :meth:`take` uses a message of ``what`` (its key below the run's root)."""
        parts = what.split("/")
        return (
            (parts[0] in ("world", "camera") and parts[-1] in ("pose", "poses") and len(parts) <= 3)
            or what == "clock"
            or (parts[0] == "cmd" and len(parts) == 2)
            or (parts[0] == "mpc" and parts[-1] == "diagnostics")
        )

    # ------------------------------------------------------------------ what comes in
    def take(self, what: str, msg: dict[str, Any]) -> list[RosOut]:
        """One message of the run (``what``: its key below the run's root), as it came: what it makes due.

        Both the wire's ``world/poses``/``camera/poses`` (every robot's, one message) and a
        recording's ``world/<robot>/pose``/``camera/<robot>/pose`` are taken.
        """
        parts = what.split("/")
        head = parts[0]
        if head in ("world", "camera") and parts[-1] in ("pose", "poses"):
            group = (
                [(p.get("robot"), p) for p in msg.get("poses", [])]
                if parts[-1] == "poses"
                else [(parts[1], msg)]
            )
            out: list[RosOut] = []
            for robot, pose in group:
                if robot in self.wheels and _is_pose(pose):
                    if head == "world":
                        self.ground(robot, pose)
                    else:
                        out += self.frame(robot, pose)
            return out
        if what == "clock":
            return self.tick(float(msg["t"]))
        if head == "cmd" and len(parts) == 2 and parts[1] in self.wheels:
            self.command(parts[1], msg)
        elif head == "mpc" and parts[-1] == "diagnostics" and parts[1] in self.wheels:
            return self.plan(parts[1], msg)
        return []

    def ground(self, robot: str, pose: dict[str, Any]) -> None:
        """A ground-truth pose of ``robot`` (the newest is the tick's at its clock)."""
        self.truth[robot] = (float(pose["x"]), float(pose["y"]), float(pose["theta"]))

    def command(self, robot: str, msg: dict[str, Any]) -> None:
        """A wheel-speed command of ``robot``, clipped to its limit as the world clips it."""
        _, _, top = self.wheels[robot]
        clip = (lambda w: max(-top, min(top, float(w)))) if top > 0 else float
        self.commands[robot] = (clip(msg["omega_l"]), clip(msg["omega_r"]))

    def start(self) -> list[RosOut]:
        """What goes out once, before the first tick: ``/tf_static``."""
        frames = [_transform(0.0, "world", "field", 0.0, 0.0, 0.0)]
        frames += [
            _transform(0.0, "world", f"obstacle_{i}", o.x, o.y, o.theta) for i, o in enumerate(self.obstacles)
        ]
        return [
            RosOut(
                "/tf_static",
                TOPIC_TYPES["/tf_static"],
                make("tf2_msgs/msg/TFMessage", transforms=frames),
                0.0,
            )
        ]

    def frame(self, robot: str, pose: dict[str, Any]) -> list[RosOut]:
        """A camera frame of ``robot`` as delivered: its ``/<robot>/camera_pose``."""
        x, y, th = (float(pose[k]) for k in ("x", "y", "theta"))
        topic = f"/{robot}/camera_pose"
        if not all(math.isfinite(v) for v in (x, y, th)) or not self.wants(topic):
            return []  # a broken frame: nothing a ROS pose can say
        t = float(pose["t"])
        msg = make("geometry_msgs/msg/PoseStamped", header=_header(t, "world"), pose=_pose(x, y, th))
        return [RosOut(topic, TOPIC_TYPES["/<robot>/camera_pose"], msg, t)]

    def plan(self, robot: str, msg: dict[str, Any]) -> list[RosOut]:
        """A follower's decision (its diagnostics): its predicted path as ``/<robot>/plan``."""
        predicted, t = msg.get("predicted"), float(msg["t"])
        if not predicted or not self.wants(f"/{robot}/plan"):
            return []
        poses = []
        for k, p in enumerate(predicted):
            theta = float(p[2]) if len(p) > 2 else 0.0
            at = t + (k + 1) * self.Ts
            poses.append(
                make(
                    "geometry_msgs/msg/PoseStamped",
                    header=_header(at, "world"),
                    pose=_pose(float(p[0]), float(p[1]), theta),
                )
            )
        path = make("nav_msgs/msg/Path", header=_header(t, "world"), poses=poses)
        return [RosOut(f"/{robot}/plan", TOPIC_TYPES["/<robot>/plan"], path, t)]

    def tick(self, t: float) -> list[RosOut]:
        """What a tick at ``t`` makes due: ``/clock``, ``/tf``, each robot's pose, odom, wheels, the scene.

        Only the topics someone hears (:attr:`wants`) are made.
        """
        wants = self.wants
        out = []
        if wants("/clock"):
            out.append(
                RosOut("/clock", TOPIC_TYPES["/clock"], make("rosgraph_msgs/msg/Clock", clock=stamp(t)), t)
            )
        seen = [r for r in self.robots if r in self.truth]
        if wants("/tf"):
            tfs = [_transform(t, "world", f"{r}/base_link", *self.truth[r]) for r in seen]
            out.append(RosOut("/tf", TOPIC_TYPES["/tf"], make("tf2_msgs/msg/TFMessage", transforms=tfs), t))
        header = _header(t, "world")
        poses = {r: _pose(*self.truth[r]) for r in seen}  # one object each for pose, odometry, scene
        for r in seen:
            if wants(f"/{r}/pose"):
                msg = make("geometry_msgs/msg/PoseStamped", header=header, pose=poses[r])
                out.append(RosOut(f"/{r}/pose", TOPIC_TYPES["/<robot>/pose"], msg, t))
            if wants(f"/{r}/odom"):
                out.append(
                    RosOut(f"/{r}/odom", TOPIC_TYPES["/<robot>/odom"], self._odom(r, header, poses[r]), t)
                )
            if wants(f"/{r}/wheels"):
                wl, wr = self.commands.get(r, (0.0, 0.0))
                speeds = np.array([wl, wr], dtype=np.float64)
                joints = make("sensor_msgs/msg/JointState", header=_header(t, f"{r}/base_link"),
                              name=["left_wheel", "right_wheel"], velocity=speeds)  # fmt: skip
                out.append(RosOut(f"/{r}/wheels", TOPIC_TYPES["/<robot>/wheels"], joints, t))
        if wants("/platoon/scene"):
            out.append(RosOut("/platoon/scene", TOPIC_TYPES["/platoon/scene"], self._scene(header, poses), t))
        return out

    def _odom(self, robot: str, header: Any, pose: Any) -> Any:
        """``robot``'s odometry: its pose, and the twist of its commanded (clipped) wheel speeds."""
        wl, wr = self.commands.get(robot, (0.0, 0.0))
        radius, track, _ = self.wheels[robot]
        v, w = unicycle_rates(radius, track, wl, wr)
        vec = "geometry_msgs/msg/Vector3"
        twist = make("geometry_msgs/msg/Twist", linear=make(vec, x=v), angular=make(vec, z=w))
        return make(
            "nav_msgs/msg/Odometry",
            header=header,
            child_frame_id=f"{robot}/base_link",
            pose=make("geometry_msgs/msg/PoseWithCovariance", pose=pose),
            twist=make("geometry_msgs/msg/TwistWithCovariance", twist=twist),
        )

    def _scene(self, header: Any, poses: dict[str, Any]) -> Any:
        """The scene's markers: each robot (its d_safe disc under it), then the obstacles."""
        if self._looks is None:  # sizes and colours, made once
            vec = "geometry_msgs/msg/Vector3"
            self._looks = {
                "body": make(vec, x=2 * self.radius, y=2 * self.radius, z=0.03),
                "disc": make(vec, x=2 * self.d_safe, y=2 * self.d_safe, z=0.002),
                "leader": _color(0.9, 0.4, 0.1),
                "follower": _color(0.2, 0.5, 0.9),
                "safe": _color(0.8, 0.1, 0.1, 0.25),
                "obstacle": _color(0.4, 0.4, 0.4),
            }
        looks, kind = self._looks, "visualization_msgs/msg/Marker"
        markers = []
        for i, (r, pose) in enumerate(poses.items()):
            color = looks["leader" if r == "leader" else "follower"]
            body = {"header": header, "id": i, "type": _CYLINDER, "pose": pose}
            markers.append(make(kind, ns="robots", color=color, scale=looks["body"], **body))
            markers.append(make(kind, ns="d_safe", color=looks["safe"], scale=looks["disc"], **body))
        for i, o in enumerate(self.obstacles):
            size = (2 * o.radius, 2 * o.radius) if o.is_circle else (o.w, o.h)
            scale = make("geometry_msgs/msg/Vector3", x=size[0], y=size[1], z=0.05)
            shape = _CYLINDER if o.is_circle else _CUBE
            pose = _pose(o.x, o.y, o.theta)
            markers.append(make(kind, header=header, ns="obstacles", id=i, type=shape, pose=pose,
                                color=looks["obstacle"], scale=scale))  # fmt: skip
        return make("visualization_msgs/msg/MarkerArray", markers=markers)
