"""The channels a run derives for Foxglove: one builder for the live view and the recording.

:class:`SceneBuilder` is fed a run's messages (key, decoded JSON) and says what to log on the
derived channels, whose names are the same in every run, so that one saved Foxglove layout fits
them all:

=========================  ==========================  ===========================================
topic                      schema (encoding)           what
=========================  ==========================  ===========================================
``foxglove/tf``            ``foxglove.FrameTransforms``  every robot's pose in the ``world`` frame (a run's
                                                       recording: every robot's in one message)
                           (protobuf)
``foxglove/scene``         ``foxglove.SceneUpdate``    robots as discs with a heading arrow, a
                           (protobuf)                  d_safe circle around each predecessor, each
                                                       follower's reference point and predicted path
                                                       (and, thin and white, the plan its predecessor
                                                       sent it over the radio);
                                                       a braked or stale robot in grey
``foxglove/<robot>/gap``   ``platoon.Gap`` (JSON)      a follower's ground-truth gap and d_safe [m]
``foxglove/<robot>/wheels`` ``platoon.Wheels`` (JSON)  a robot's commanded wheel speeds [rad/s]
``foxglove/<robot>/status`` ``platoon.Status`` (JSON)  a follower's MPC step: feasible, cost, modes,
                                                       solve_ms, held_back, status
=========================  ==========================  ===========================================

The typed messages are the Foxglove SDK's own (``foxglove.messages``), encoded as the SDK encodes
them, with the SDK's full protobuf descriptor as their schema.  Transforms and the scene are
derived at most every ``period`` of sim time.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import foxglove
import msgspec
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from platoon.problem.chain import robot_names

__all__ = ["Derived", "SceneBuilder", "DERIVED_JSON_SCHEMAS", "TF_TOPIC", "SCENE_TOPIC", "robot_topic"]

TF_TOPIC = "foxglove/tf"
SCENE_TOPIC = "foxglove/scene"

_NUM = {"type": "number"}
#: JSON schemas of the derived per-robot channels.
DERIVED_JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "gap": {
        "title": "platoon.Gap",
        "type": "object",
        "required": ["t", "gap", "d_safe"],
        "properties": {"t": _NUM, "gap": _NUM, "d_safe": _NUM},
    },
    "wheels": {
        "title": "platoon.Wheels",
        "type": "object",
        "required": ["t", "omega_l", "omega_r"],
        "properties": {"t": _NUM, "omega_l": _NUM, "omega_r": _NUM},
    },
    "status": {
        "title": "platoon.Status",
        "type": "object",
        "required": ["t"],
        "properties": {
            "t": _NUM,
            "feasible": {"type": "boolean"},
            "cost": {"type": ["number", "null"]},
            "modes": {"type": "array"},
            "solve_ms": _NUM,
            "held_back": {"type": "boolean"},
            "status": {"type": "string"},
        },
    },
}
_STATUS_FIELDS = ("feasible", "cost", "modes", "solve_ms", "held_back", "status")
#: A colour per robot (tab10), the leader first; a braked or stale robot is drawn in grey.
_PALETTE = [
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
    (0.5, 0.5, 0.5),
]
_GREY = (0.35, 0.35, 0.35)


def robot_topic(robot: str, what: str) -> str:
    """The run-independent derived topic ``foxglove/<robot>/<what>``."""
    return f"foxglove/{robot}/{what}"


def _json_schema(name: str) -> foxglove.Schema:
    body = DERIVED_JSON_SCHEMAS[name]
    return foxglove.Schema(name=body["title"], encoding="jsonschema", data=json.dumps(body).encode())


@dataclass(frozen=True)
class Derived:
    """One message for a derived channel: its topic, schema, message encoding, payload and time."""

    topic: str
    schema: foxglove.Schema
    encoding: str  # "protobuf" or "json"
    payload: bytes
    log_ns: int


def _stamp(t: float) -> Timestamp:
    ns = int(round(t * 1e9))
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _yaw(th: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(th / 2), w=math.cos(th / 2))


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


@dataclass
class _Robot:
    pose: tuple[float, float, float] | None = None
    t: float = -math.inf
    reference: list[float] | None = None
    predicted: list[list[float]] = field(default_factory=list)
    #: the newest plan of its predecessor it received over the radio (issue 27)
    received: list[list[float]] = field(default_factory=list)
    stale: bool = False
    braked: bool = False


class SceneBuilder:
    """Derive the Foxglove channels from a run's messages.

    Parameters
    ----------
    followers : int
        K: the robots are ``leader``, ``f1`` ... ``fK`` (their colours follow the chain).
    d_safe : float
        Safe distance [m] (the circle drawn around each predecessor).
    robot_radius : float
        Radius of the discs drawn for the robots [m].
    period : float
        Least sim time [s] between two derived transforms or scenes (0: at every pose).
    obstacles : sequence of mapping
        The run's ``world.obstacles`` tables (circles ``x, y, radius``; boxes ``x, y, w, h,
        theta``), drawn in every scene as the entity ``obstacles``.
    radii : mapping of str to float
        Robots drawn with a radius [m] of their own (``robots.<name>.world.robot_radius``).
    """

    def __init__(
        self,
        *,
        followers: int,
        d_safe: float,
        robot_radius: float,
        period: float,
        obstacles: Sequence[Mapping[str, float]] = (),
        radii: Mapping[str, float] | None = None,
    ) -> None:
        self.d_safe, self.radius, self.period = d_safe, robot_radius, period
        self._radii = dict(radii or {})
        self._order = robot_names(followers)
        self._robots = {name: _Robot() for name in self._order}
        #: who follows whom (issue 27's maneuvers change it on the ``topology`` key), leader first
        self._chain: tuple[str, ...] = tuple(self._order)
        self._last_scene = -math.inf
        self._tf_schema = FrameTransforms.get_schema()
        self._scene_schema = SceneUpdate.get_schema()
        self._json = {name: _json_schema(name) for name in DERIVED_JSON_SCHEMAS}
        # The d_safe circle, made once: each scene places it with its line's pose.
        self._ring = [
            Point3(x=d_safe * math.cos(a), y=d_safe * math.sin(a), z=0.0)
            for a in (2 * math.pi * k / 48 for k in range(48))
        ]
        # What every scene draws alike, made once (a scene is a few hundred of these objects).
        self._paint = {
            name: (_color(rgb, 0.8), _color(rgb))
            for name, rgb in [
                *((n, _PALETTE[i % len(_PALETTE)]) for i, n in enumerate(self._order)),
                ("", _GREY),
            ]
        }
        self._white, self._red = _color((1.0, 1.0, 1.0)), _color((0.9, 0.2, 0.2), 0.7)
        self._level = _yaw(0.0)
        self._disc = Vector3(x=2 * robot_radius, y=2 * robot_radius, z=0.02)
        self._discs = {n: Vector3(x=2 * r, y=2 * r, z=0.02) for n, r in self._radii.items()}
        self._obstacles = self._obstacle_shapes(obstacles)
        self._dot = Vector3(x=0.015, y=0.015, z=0.015)
        # Sorted keys and compact, as json.dumps(sort_keys=True) gave them, a tenth of its cost;
        # Foxglove reads the numbers alike (a non-finite one is null, which it reads, not NaN).
        self._encode = msgspec.json.Encoder(order="sorted").encode

    @classmethod
    def for_config(cls, cfg: dict[str, Any]) -> SceneBuilder:
        """The builder for a run's config (the nested dict a recording's metadata holds)."""
        mpc, world = cfg.get("mpc", {}), cfg.get("world", {})
        radii = {
            name: float(own["world"]["robot_radius"])
            for name, own in cfg.get("robots", {}).items()
            if "robot_radius" in own.get("world", {})
        }
        return cls(
            followers=int(cfg.get("platoon", {}).get("followers", 1)),
            d_safe=float(mpc.get("d_safe", 0.15)),
            robot_radius=float(world.get("robot_radius", 0.035)),
            period=float(mpc.get("Ts", 0.11)) / 2,
            obstacles=world.get("obstacles", ()),
            radii=radii,
        )

    def _json_msg(self, topic: str, kind: str, body: dict[str, Any], t: float) -> Derived:
        return Derived(topic, self._json[kind], "json", self._encode(body), int(round(t * 1e9)))

    def feed(self, key: str, msg: dict[str, Any] | None) -> list[Derived]:
        """The derived messages that ``msg`` (received on ``key``) makes due; [] for most."""
        if msg is None or not isinstance(msg.get("t"), (int, float)) or not math.isfinite(msg["t"]):
            return []
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != "platoon" or (len(parts) == 5 and parts[3] not in self._robots):
            return []
        kind, t = parts[2], float(msg["t"])
        if kind == "world" and parts[-1] == "poses" and len(parts) == 4:
            return self._instant(msg, t)
        if kind == "world" and parts[-1] == "pose" and len(parts) == 5:
            return self._pose(parts[3], msg, t)
        if kind == "cmd" and len(parts) == 4 and parts[3] in self._robots:
            robot = self._robots[parts[3]]
            robot.braked = False  # a fresh command: the watchdog lets go
            return [
                self._json_msg(
                    robot_topic(parts[3], "wheels"),
                    "wheels",
                    {"t": t, "omega_l": msg.get("omega_l"), "omega_r": msg.get("omega_r")},
                    t,
                )
            ]
        if kind == "mpc" and parts[-1] == "diagnostics" and len(parts) == 5:
            robot = self._robots[parts[3]]
            reference, predicted = msg.get("reference"), msg.get("predicted")
            robot.reference = reference if isinstance(reference, list) else None
            robot.predicted = predicted if isinstance(predicted, list) else []
            robot.stale = msg.get("status") in ("stale", "no_observation")
            body = {"t": t, **{k: msg[k] for k in _STATUS_FIELDS if k in msg}}
            return [self._json_msg(robot_topic(parts[3], "status"), "status", body, t)]
        if kind == "topology" and len(parts) == 3:
            chain = msg.get("chain")
            if isinstance(chain, list) and all(n in self._robots for n in chain):
                self._chain = tuple(chain)
            return []
        if kind == "radio" and parts[-1] == "ready" and len(parts) == 4:
            self._received(msg)
            return []
        if kind == "world" and parts[-1] == "events":
            for name in msg.get("robots", []) if msg.get("kind") in ("watchdog_brake", "stop") else []:
                if name in self._robots:
                    self._robots[name].braked = True
        return []

    def _received(self, msg: dict[str, Any]) -> None:
        """The radio's deliveries of a tick: each follower's newest plan of its predecessor."""
        plans = msg.get("plans")
        for name, got in (plans if isinstance(plans, dict) else {}).items():
            if name not in self._robots or name == self._order[0] or not isinstance(got, list):
                continue
            ahead = self._chain[self._chain.index(name) - 1] if name in self._chain else ""
            mine = [p for p in got if isinstance(p, dict) and p.get("robot") == ahead]
            if mine and isinstance(mine[-1].get("plan"), list):
                self._robots[name].received = mine[-1]["plan"]

    def _pose(self, name: str, msg: dict[str, Any], t: float) -> list[Derived]:
        try:
            pose = (float(msg["x"]), float(msg["y"]), float(msg["theta"]))
        except (KeyError, TypeError, ValueError):
            return []
        robot = self._robots[name]
        due = t - robot.t >= self.period - 1e-9 or t < robot.t
        robot.pose = pose
        if not due:
            return []
        robot.t = t
        out = [self._transform(name, pose, t)]
        if name == self._order[-1]:  # the last of the chain's poses of this instant: draw it all
            out += self._gaps(t)
            if t - self._last_scene >= self.period - 1e-9 or t < self._last_scene:
                self._last_scene = t
                out.append(self._scene(t))
        return out

    def _instant(self, msg: dict[str, Any], t: float) -> list[Derived]:
        """Every robot's ground truth at ``t`` (a ``world/poses`` message): one transform message."""
        named = []
        for pose in msg.get("poses", []):
            name = pose.get("robot") if isinstance(pose, dict) else None
            robot = self._robots.get(name) if isinstance(name, str) else None
            try:
                xyth = (float(pose["x"]), float(pose["y"]), float(pose["theta"]))
            except (KeyError, TypeError, ValueError):
                continue
            if robot is not None:
                robot.pose = xyth
                named.append((pose["robot"], xyth))
        if not named or not (t - self._last_scene >= self.period - 1e-9 or t < self._last_scene):
            return []
        self._last_scene = t
        for name, _ in named:
            self._robots[name].t = t
        tfs = [self._frame(name, xyth, t) for name, xyth in named]
        data = FrameTransforms(transforms=tfs).encode()
        return [
            Derived(TF_TOPIC, self._tf_schema, "protobuf", data, int(round(t * 1e9))),
            *self._gaps(t),
            self._scene(t),
        ]

    @staticmethod
    def _frame(name: str, pose: tuple[float, float, float], t: float) -> FrameTransform:
        return FrameTransform(
            timestamp=_stamp(t),
            parent_frame_id="world",
            child_frame_id=name,
            translation=Vector3(x=pose[0], y=pose[1], z=0.0),
            rotation=_yaw(pose[2]),
        )

    def _transform(self, name: str, pose: tuple[float, float, float], t: float) -> Derived:
        msg = FrameTransforms(transforms=[self._frame(name, pose, t)])
        return Derived(TF_TOPIC, self._tf_schema, "protobuf", msg.encode(), int(round(t * 1e9)))

    def _gaps(self, t: float) -> list[Derived]:
        out = []
        for ahead_name, name in zip(self._chain, self._chain[1:]):  # to the predecessor in force
            me, ahead = self._robots[name].pose, self._robots[ahead_name].pose
            if me is None or ahead is None:
                continue
            gap = math.hypot(me[0] - ahead[0], me[1] - ahead[1])
            out.append(
                self._json_msg(
                    robot_topic(name, "gap"), "gap", {"t": t, "gap": gap, "d_safe": self.d_safe}, t
                )
            )
        return out

    def _scene(self, t: float) -> Derived:
        stamp = _stamp(t)
        entities = [
            self._entity(name, pose, stamp)
            for name in self._order
            if (pose := self._robots[name].pose) is not None
        ]
        if self._obstacles is not None:
            cylinders, cubes = self._obstacles
            entities.append(
                SceneEntity(
                    timestamp=stamp, frame_id="world", id="obstacles", cylinders=cylinders, cubes=cubes
                )
            )
        msg = SceneUpdate(entities=entities)
        return Derived(SCENE_TOPIC, self._scene_schema, "protobuf", msg.encode(), int(round(t * 1e9)))

    def _obstacle_shapes(self, obstacles: Sequence[Mapping[str, float]]) -> tuple[list, list] | None:
        """The obstacles' primitives, made once: circles as cylinders, boxes as cubes, 5 cm tall, grey."""
        if not obstacles:
            return None
        cylinders, cubes, grey = [], [], _color(_GREY, 0.9)
        for o in obstacles:
            if "radius" in o:
                at = Pose(position=Vector3(x=o["x"], y=o["y"], z=0.025), orientation=self._level)
                size = Vector3(x=2 * o["radius"], y=2 * o["radius"], z=0.05)
                cylinders.append(CylinderPrimitive(pose=at, size=size, color=grey))
            else:
                turn = _yaw(o.get("theta", 0.0))
                at = Pose(position=Vector3(x=o["x"], y=o["y"], z=0.025), orientation=turn)
                cubes.append(CubePrimitive(pose=at, size=Vector3(x=o["w"], y=o["h"], z=0.05), color=grey))
        return cylinders, cubes

    def _entity(self, name: str, pose: tuple[float, float, float], stamp: Timestamp) -> SceneEntity:
        robot = self._robots[name]
        x, y, th = pose
        face, solid = self._paint["" if robot.stale or robot.braked else name]
        r, turn, level = self._radii.get(name, self.radius), _yaw(th), self._level
        size = self._discs.get(name, self._disc)
        disc = CylinderPrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=0.01), orientation=turn), size=size, color=face
        )
        arrow = ArrowPrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=0.03), orientation=turn),
            shaft_length=1.2 * r,
            shaft_diameter=0.2 * r,
            head_length=0.5 * r,
            head_diameter=0.5 * r,
            color=self._white,
        )
        label = TextPrimitive(
            pose=Pose(position=Vector3(x=x, y=y, z=0.08), orientation=level),
            billboard=True,
            font_size=12.0,
            scale_invariant=True,
            color=self._white,
            text=name,
        )
        lines, spheres = [], []
        if name in self._chain[:-1]:  # someone's predecessor: its d_safe circle
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineLoop,
                    pose=Pose(position=Vector3(x=x, y=y, z=0.005), orientation=level),
                    thickness=0.004,
                    points=self._ring,
                    color=self._red,
                )
            )
        if robot.reference is not None and len(robot.reference) >= 2:
            rx, ry = float(robot.reference[0]), float(robot.reference[1])
            at = Pose(position=Vector3(x=rx, y=ry, z=0.01), orientation=level)
            spheres.append(SpherePrimitive(pose=at, size=self._dot, color=solid))
        if robot.predicted:
            path = [Point3(x=x, y=y, z=0.01)] + [
                Point3(x=float(p[0]), y=float(p[1]), z=0.01) for p in robot.predicted if len(p) >= 2
            ]
            lines.append(
                LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.003, points=path, color=solid)
            )
        if robot.received:  # beside its own: the plan its predecessor sent it, thin and white
            path = [
                Point3(x=float(p[0]), y=float(p[1]), z=0.012)
                for p in robot.received
                if isinstance(p, list) and len(p) >= 2 and all(isinstance(v, (int, float)) for v in p[:2])
            ]
            if len(path) >= 1:
                lines.append(
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineStrip, thickness=0.0015, points=path, color=self._white
                    )
                )
        return SceneEntity(
            timestamp=stamp,
            frame_id="world",
            id=name,
            cylinders=[disc],
            arrows=[arrow],
            texts=[label],
            lines=lines,
            spheres=spheres,
        )
