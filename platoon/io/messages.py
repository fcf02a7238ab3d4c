"""Every key and message of a run, in one place.

Keys live under ``platoon/<run>/``:

================================================  ============  ==================================
key                                               schema        published by
================================================  ============  ==================================
``world/poses``                                   ``poses``     world: every robot's ground truth, per substep
``world/events``                                  ``event``     world: collisions, watchdog brakes
``world/done``                                    ``done``      world: the run is over
``control/stop``                                  ``stop``      launcher: brake all and end the run
``control/brake``                                 ``brake``     launcher: these robots stand, the run goes on
``config``                                        (queryable)   launcher: the run's config and its hash
``camera/poses``                                  ``poses``     camera: the frames delivered at a tick
``camera/ready``                                  ``ready``     camera: all frames due by ``t`` sent
``cmd/<robot>``                                   ``command``   controller / leader: wheel speeds
``mpc/<robot>/diagnostics``                       ``diagnostics`` controller
``clock``                                         ``clock``     world: tick ``n`` begins at ``t``
``timing/world``                                  ``timing``    world: wall stamps of each tick
``alive/<node>``                                  (liveliness)  every node, a Zenoh liveliness token
``node/<node>``                                   ``node``      every platoon node, once: what it is
``viewer``                                        ``viewer``    viewer: where Foxglove connects
================================================  ============  ==================================

On the wire the world and the camera send one message per instant (``poses``: ``{"t", "poses"}``,
a list of ``pose`` objects that name their robot); a recording keeps them as they were before, one
channel per robot (``world/<robot>/pose``, ``camera/<robot>/pose``, ``t`` of a frame = its capture),
each payload the bytes of its object in the list (:func:`split`), so readers of recordings, old and
new, see one kind of file.

The channels derived for Foxglove (``foxglove/tf``, ``foxglove/scene``, ``foxglove/<robot>/gap``,
``.../wheels``, ``.../status``) are not keys of the bus: the recorder and the viewer make them,
with the same names in every run (see :mod:`platoon.io.scene`).

Payloads are compact JSON with sorted keys, so equal messages are equal bytes.  Sim time ``t`` is
in seconds; no wall time appears in world, camera or command payloads.  Wall time lives in
``timing/world`` and in diagnostics (``step_start``), both read from ``time.monotonic()``
(CLOCK_MONOTONIC, one clock for every process of a machine), for latency measurements.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from typing import Any, TypeVar

import msgspec

from platoon.errors import UsageError
from platoon.problem.chain import robot_names

__all__ = [
    "Keys",
    "SCHEMAS",
    "encode",
    "encode_frame",
    "finite",
    "json_safe",
    "decode",
    "schema_for_key",
    "robot_names",
    "parse",
    "conforms",
    "MAX_PAYLOAD",
    "split",
    "poses",
    "poses_by_robot",
    "read_once",
    "loads",
    "poses_payload",
    "per_robot",
]

#: Payloads above this size are dropped unread [bytes].
MAX_PAYLOAD = 64 * 1024


class Keys:
    """Key builders for one run."""

    def __init__(self, run: str) -> None:
        if not run or any(c in run for c in "/*$?# "):
            raise UsageError(f"run id must be a non-empty key chunk, got {run!r}")
        self.run = run
        self.root = f"platoon/{run}"

    def world_pose(self, robot: str) -> str:
        """Ground truth of ``robot``: a recording's channel (the wire has :attr:`world_poses`)."""
        return f"{self.root}/world/{robot}/pose"

    def camera_pose(self, robot: str) -> str:
        """Observed pose of ``robot``: a recording's channel (the wire has :attr:`camera_poses`)."""
        return f"{self.root}/camera/{robot}/pose"

    @property
    def world_poses(self) -> str:
        """Ground truth of every robot at one instant (the wire; recorded per robot)."""
        return f"{self.root}/world/poses"

    @property
    def camera_poses(self) -> str:
        """The frames the camera delivers at one tick (the wire; recorded per robot)."""
        return f"{self.root}/camera/poses"

    def cmd(self, robot: str) -> str:
        """Wheel command of ``robot``."""
        return f"{self.root}/cmd/{robot}"

    def diagnostics(self, robot: str) -> str:
        """The MPC diagnostics of follower ``robot``."""
        return f"{self.root}/mpc/{robot}/diagnostics"

    @property
    def clock(self) -> str:
        """The world's tick."""
        return f"{self.root}/clock"

    @property
    def camera_ready(self) -> str:
        """The camera's end of a tick."""
        return f"{self.root}/camera/ready"

    def plan(self, robot: str) -> str:
        """The plan ``robot`` sends over the radio each tick (issue 27)."""
        return f"{self.root}/radio/plan/{robot}"

    @property
    def radio_ready(self) -> str:
        """The radio's end of a tick: the plans it delivers then, per receiver."""
        return f"{self.root}/radio/ready"

    @property
    def topology(self) -> str:
        """Who follows whom (issue 27's maneuvers): the chain in force from a tick on."""
        return f"{self.root}/topology"

    @property
    def events(self) -> str:
        """Collisions, watchdog brakes, stops."""
        return f"{self.root}/world/events"

    @property
    def done(self) -> str:
        """The world's last word."""
        return f"{self.root}/world/done"

    @property
    def fault(self) -> str:
        """The launcher's record of each fault of the scenario it injected (``[[faults]]``)."""
        return f"{self.root}/control/fault"

    @property
    def stop(self) -> str:
        """The launcher's stop request."""
        return f"{self.root}/control/stop"

    @property
    def brake(self) -> str:
        """The launcher's brake request: robots whose node died stand (``on_failure = "brake"``)."""
        return f"{self.root}/control/brake"

    @property
    def config(self) -> str:
        """Where the launcher answers queries with the run's resolved config and its hash."""
        return f"{self.root}/config"

    @property
    def timing(self) -> str:
        """Wall-clock stamps of each tick."""
        return f"{self.root}/timing/world"

    def alive(self, node: str) -> str:
        """Liveliness token of ``node``."""
        return f"{self.root}/alive/{node}"

    def node(self, node: str) -> str:
        """Where ``node`` says, once, what it is (kind, version, command: provenance)."""
        return f"{self.root}/node/{node}"

    @property
    def all(self) -> str:
        """Every key of the run."""
        return f"{self.root}/**"

    @property
    def tf(self) -> str:
        """Where recordings before the derived channels kept their transforms (JSON)."""
        return f"{self.root}/foxglove/tf"

    @property
    def scene(self) -> str:
        """Where recordings before the derived channels kept their scene (JSON)."""
        return f"{self.root}/foxglove/scene"

    @property
    def viewer(self) -> str:
        """The live viewer's address (``{"url": "ws://..."}``), served to queries."""
        return f"{self.root}/viewer"


_NUM = {"type": "number"}
_INT = {"type": "integer"}

SCHEMAS: dict[str, dict[str, Any]] = {
    "pose": {
        "title": "platoon.Pose",
        "type": "object",
        "required": ["t", "x", "y", "theta"],
        "properties": {"t": _NUM, "x": _NUM, "y": _NUM, "theta": _NUM, "robot": {"type": "string"}},
    },
    "poses": {
        "title": "platoon.Poses",
        "type": "object",
        "required": ["t", "poses"],
        "properties": {"t": _NUM, "poses": {"type": "array"}},
    },
    "command": {
        "title": "platoon.Command",
        "type": "object",
        "required": ["t", "tick", "omega_l", "omega_r"],
        "properties": {"t": _NUM, "tick": _INT, "omega_l": _NUM, "omega_r": _NUM},
    },
    "diagnostics": {
        "title": "platoon.Diagnostics",
        "type": "object",
        "required": ["t", "tick", "feasible", "cost", "modes", "solve_ms"],
        "properties": {
            "t": _NUM,
            "tick": _INT,
            "feasible": {"type": "boolean"},
            "cost": {"type": ["number", "null"]},
            "modes": {"type": "array", "items": _INT},
            "solve_ms": _NUM,
            "qps": _INT,
            "reference": {"type": "array"},
            "own_t": _NUM,
            "lead_t": _NUM,
            "pose": {"type": "array"},
            "held_back": {"type": "boolean"},
            "lead_frames": {"type": "array", "items": _NUM},
            "step_start": _NUM,
            "predicted": {"type": "array"},
            "optimal": {"type": "boolean"},
            "solver_ms": _NUM,
            "margin": _NUM,
            "d_des": _NUM,
        },
    },
    "clock": {
        "title": "platoon.Clock",
        "type": "object",
        "required": ["t", "tick"],
        "properties": {"t": _NUM, "tick": _INT},
    },
    "ready": {
        "title": "platoon.CameraReady",
        "type": "object",
        "required": ["t", "tick", "frames"],
        "properties": {"t": _NUM, "tick": _INT, "frames": {"type": "object"}},
    },
    "plan": {
        "title": "platoon.Plan",
        "type": "object",
        "required": ["t", "tick", "robot", "plan"],
        "properties": {
            "t": _NUM,
            "tick": _INT,
            "robot": {"type": "string"},
            "plan": {"type": ["array", "null"]},
        },
    },
    "radio_ready": {
        "title": "platoon.RadioReady",
        "type": "object",
        "required": ["t", "tick", "plans"],
        "properties": {"t": _NUM, "tick": _INT, "plans": {"type": "object"}},
    },
    "topology": {
        "title": "platoon.Topology",
        "type": "object",
        "required": ["t", "tick", "chain"],
        "properties": {"t": _NUM, "tick": _INT, "chain": {"type": "array", "items": {"type": "string"}}},
    },
    "event": {
        "title": "platoon.Event",
        "type": "object",
        "required": ["t", "kind"],
        "properties": {"t": _NUM, "kind": {"type": "string"}, "robots": {"type": "array"}},
    },
    "fault": {
        "title": "platoon.Fault",
        "type": "object",
        "required": ["t", "kind", "fault", "node", "at"],
        "properties": {
            "t": _NUM,
            "tick": _INT,
            "kind": {"type": "string"},
            "fault": {"type": "string"},
            "node": {"type": "string"},
            "at": _NUM,
            "arg": _NUM,
            "until": _NUM,
            "injected": {"type": "boolean"},
        },
    },  # fmt: skip
    "stop": {
        "title": "platoon.Stop",
        "type": "object",
        "required": ["reason"],
        "properties": {"reason": {"type": "string"}},
    },
    "brake": {
        "title": "platoon.Brake",
        "type": "object",
        "required": ["robots", "reason"],
        "properties": {"robots": {"type": "array"}, "reason": {"type": "string"}},
    },
    "timing": {
        "title": "platoon.Timing",
        "type": "object",
        "required": ["t", "tick", "sent", "arrivals"],
        "properties": {"t": _NUM, "tick": _INT, "sent": _NUM, "arrivals": {"type": "object"}},
    },
    "viewer": {
        "title": "platoon.Viewer",
        "type": "object",
        "required": ["url"],
        "properties": {"url": {"type": "string"}},
    },
    "node": {
        "title": "platoon.Node",
        "type": "object",
        "required": ["node", "kind", "version"],
        "properties": {
            "node": {"type": "string"},
            "robot": {"type": "string"},
            "kind": {"type": "string"},
            "version": {"type": "string"},
            "command": {"type": "string"},
            "error": {"type": "string"},
            "source": {
                "type": "object",
                "properties": {
                    "path": {"type": "string"},
                    "sha256": {"type": "string"},
                    "package": {"type": "string"},
                    "package_version": {"type": "string"},
                },
            },
        },
    },
    "done": {
        "title": "platoon.Done",
        "type": "object",
        "required": ["t", "tick", "reason"],
        "properties": {"t": _NUM, "tick": _INT, "reason": {"type": "string"}},
    },
}


def _plain(obj: Any) -> Any:
    """A numpy scalar as the Python number it holds (what ``json`` took as a float)."""
    item = getattr(obj, "item", None)
    if callable(item) and getattr(obj, "shape", None) == ():
        return item()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


_ENCODER = msgspec.json.Encoder(order="sorted", enc_hook=_plain)


def encode(msg: Any) -> bytes:
    """Compact, key-sorted JSON: equal messages are equal bytes.

    msgspec's encoder (a tenth of a microsecond per key): numbers as their shortest round trip
    (``1e-6``), text as UTF-8.  A number that is not finite goes out as ``null``, which every
    schema refuses where a number is required: whoever computes a number that must be finite (a
    command, a pose) checks it first (:func:`finite`).
    """
    return _ENCODER.encode(msg)


def json_safe(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def finite(*values: float) -> bool:
    """Whether every value is a finite number."""
    # v - v is 0 for a finite number and NaN for NaN or an infinity, which the sum keeps: a loop,
    # not all() over a generator (twice as fast for the two or three of a command or pose).
    total = 0.0
    for v in values:
        total += v - v
    return total == 0.0


def encode_frame(frame: dict[str, Any]) -> bytes:
    """:func:`encode`, but a frame with a number that is not finite keeps it as JSON's ``NaN`` token.

    A broken camera sends broken numbers (``camera.bad``): the readers must see and drop them.
    """
    out = _ENCODER.encode(frame)
    if b"null" not in out:  # a frame has no null of its own: a null here was a NaN or infinity
        return out
    return json.dumps(frame, separators=(",", ":"), sort_keys=True).encode()


#: msgspec's decoder of any JSON: the same Python values as ``json.loads``, a few times faster.
_ANY = msgspec.json.Decoder()


def loads(payload: bytes) -> Any:
    """``json.loads``, fast: msgspec first, ``json`` for what only it reads (NaN tokens, 1e999)."""
    try:
        return _ANY.decode(payload)
    except msgspec.DecodeError:
        return json.loads(payload)


def decode(payload: bytes) -> dict[str, Any]:
    """JSON object from bytes; ValueError if it is not one."""
    msg = loads(payload)
    if not isinstance(msg, dict):
        raise ValueError("payload is not a JSON object")
    return msg


def schema_for_key(key: str) -> str | None:
    """Name of the schema for a key of a run, from its shape; None for unknown keys."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "platoon":
        return None
    rest = parts[2:]
    if rest[-1] == "pose" and rest[0] in ("world", "camera") and len(rest) == 3:
        return "pose"
    if rest[0] == "cmd":
        return "command"
    if rest[0] == "mpc" and rest[-1] == "diagnostics":
        return "diagnostics"
    if rest[0] == "node" and len(rest) == 2:
        return "node"
    if rest[:2] == ["radio", "plan"] and len(rest) == 3:
        return "plan"
    return {
        ("clock",): "clock",
        ("world", "poses"): "poses",
        ("camera", "poses"): "poses",
        ("camera", "ready"): "ready",
        ("radio", "ready"): "radio_ready",
        ("topology",): "topology",
        ("world", "events"): "event",
        ("world", "done"): "done",
        ("control", "stop"): "stop",
        ("control", "brake"): "brake",
        ("control", "fault"): "fault",
        ("timing", "world"): "timing",
        ("viewer",): "viewer",
    }.get(tuple(rest))


def _is_number(v: Any) -> bool:
    t = type(v)
    if t is float:
        return v - v == 0.0  # False for NaN and the infinities
    if t is int:
        return True
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


_TYPES = {
    "number": _is_number,
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "string": lambda v: isinstance(v, str),
    "array": lambda v: isinstance(v, list),
    "object": lambda v: isinstance(v, dict),
    "null": lambda v: v is None,
}
_ABSENT = object()
# Per schema (by identity): (schema, required keys, (key, type tests) per typed property).  Every
# node checks every message it takes; walking the schema dicts each time was half the cost.  The
# entry holds the schema, so its id cannot pass to another object while it is cached.
_CHECKS: dict[int, tuple] = {}


def _checks(schema: dict[str, Any]) -> tuple:
    entry = _CHECKS.get(id(schema))
    if entry is None:
        props = []
        for key, prop in schema.get("properties", {}).items():
            if "type" in prop:
                kinds = prop["type"] if isinstance(prop["type"], list) else [prop["type"]]
                props.append((key, tuple(_TYPES[k] for k in kinds)))
        entry = (schema, tuple(schema.get("required", ())), tuple(props))
        _CHECKS[id(schema)] = entry
    return entry


def conforms(msg: dict[str, Any], schema: dict[str, Any]) -> bool:
    """Whether ``msg`` has the required keys and property types of ``schema`` (a JSON schema)."""
    _, required, props = _checks(schema)
    for key in required:
        if key not in msg:
            return False
    for key, tests in props:
        v = msg.get(key, _ABSENT)
        if v is _ABSENT:
            continue
        for test in tests:
            if test(v):
                break
        else:
            return False
    return True


def parse(payload: bytes, schema: str) -> dict[str, Any] | None:
    """The message, or None if it is oversized, not JSON, or not of ``schema``'s shape.

    Nodes drop (and count) what this rejects and keep running: a stranger on the bus, a
    truncated write or a NaN must never take a node down.
    """
    if len(payload) > MAX_PAYLOAD:
        return None
    try:
        msg = decode(payload)
    except ValueError:
        return None
    return msg if conforms(msg, SCHEMAS[schema]) else None


def poses_payload(t: float, poses: list[bytes]) -> bytes:
    """One ``poses`` message from the payloads of its ``pose`` objects (as :func:`encode` writes).

    Joined as bytes, so each object's bytes in the list are the bytes it has on its own: the
    recorder splits them back unchanged (:func:`split`).
    """
    return b'{"poses":[' + b",".join(poses) + b'],"t":' + _ENCODER.encode(t) + b"}"


class _Poses(msgspec.Struct):
    poses: list[msgspec.Raw]


class _Whose(msgspec.Struct):
    robot: str
    t: float


_POSES = msgspec.json.Decoder(_Poses)
_WHOSE = msgspec.json.Decoder(_Whose)


def _named(payload: bytes) -> list[dict[str, Any]] | None:
    """The pose objects of a ``poses`` message that name their robot and time; None if unreadable."""
    try:
        msg = loads(payload)
    except ValueError:
        return None
    items = msg.get("poses") if isinstance(msg, dict) else None
    if not isinstance(items, list):
        return None
    return [
        p
        for p in items
        if isinstance(p, dict) and isinstance(p.get("robot"), str) and type(p.get("t")) in (int, float)
    ]


_T = TypeVar("_T")


def read_once(read: Callable[[bytes], _T]) -> Callable[[bytes], _T]:
    """``read(payload)``, remembered for the last payload object it was given.

    The one-process engine hands the same bytes object to every reader of a message (each
    follower of a tick): it is read then once.  What it returns is shared: nobody changes it.
    """
    last: list[Any] = [None, None]

    @functools.wraps(read)
    def once(payload: bytes) -> _T:
        if payload is not last[0]:
            last[:] = [payload, read(payload)]
        return last[1]

    return once


@read_once
def poses(payload: bytes) -> list[tuple[str, dict[str, Any] | None]] | None:
    """A ``poses`` message as (robot, the pose or None if not of the ``pose`` schema) per pose.

    What a node that uses the poses reads (one decode of the whole message); the same poses,
    and the same verdicts, as :func:`split` followed by :func:`parse` of each.  None if unreadable.
    """
    return _poses(payload)


@read_once
def poses_by_robot(payload: bytes) -> dict[str, list[dict[str, Any] | None]] | None:
    """:func:`poses` by robot, each robot's in the message's order; None if unreadable.

    What a reader of a few robots' poses looks up: a follower of a long chain reads its own
    robots', not every robot's (the one-process engine's followers read each tick's message
    once each: over every robot's poses, a chain's steps would grow with its square).
    """
    frames = poses(payload)
    if frames is None:
        return None
    out: dict[str, list[dict[str, Any] | None]] = {}
    for robot, frame in frames:
        out.setdefault(robot, []).append(frame)
    return out


def _poses(payload: bytes) -> list[tuple[str, dict[str, Any] | None]] | None:
    if len(payload) > MAX_PAYLOAD:
        return None
    named = _named(payload)
    if named is None:
        return None
    return [(p["robot"], p if _is_pose(p) else None) for p in named]


def _is_pose(p: dict[str, Any]) -> bool:
    """``conforms(p, SCHEMAS["pose"])`` for a pose that names its robot, as JSON decodes it (fast)."""
    for key in ("t", "x", "y", "theta"):
        v = p.get(key)
        if type(v) is float:
            if v - v != 0.0:  # NaN or infinite
                return False
        elif type(v) is not int:
            return conforms(p, SCHEMAS["pose"])  # None, a bool, a number of another type: as ever
    return True


def _split_slowly(payload: bytes) -> list[tuple[str, float, bytes]] | None:
    """:func:`split` for what msgspec refuses: JSON's NaN tokens of a broken camera, say."""
    named = _named(payload)
    if named is None:
        return None
    # Written by encode_frame: written again, the bytes are the same.
    return [(p["robot"], float(p["t"]), encode_frame(p)) for p in named]


def split(payload: bytes) -> list[tuple[str, float, bytes]] | None:
    """A ``poses`` message as (robot, t, the pose's own bytes) per pose; None if unreadable.

    A pose that names no robot or has no time is left out.  The bytes of each pose are those it
    has in the message, which are those :func:`encode` gives it alone.
    """
    if len(payload) > MAX_PAYLOAD:
        return None
    try:
        raws = _POSES.decode(payload).poses
        out = []
        for raw in raws:
            whose = _WHOSE.decode(raw)
            out.append((whose.robot, whose.t, bytes(raw)))
        return out
    except (msgspec.DecodeError, msgspec.ValidationError):
        return _split_slowly(payload)


#: Keys (after ``platoon/<run>/``) whose messages hold poses of every robot, and their robots' kind.
_BATCHED = {"world/poses": "world", "camera/poses": "camera"}


def per_robot(key: str, payload: bytes) -> list[tuple[str, float, bytes]] | None:
    """A ``world/poses`` or ``camera/poses`` message as (robot's key, t, bytes) per pose.

    The robot's key is the ``world/<robot>/pose`` or ``camera/<robot>/pose`` of a recording.
    None for any other key, and for such a message that cannot be read (kept as it came).
    """
    root, _, rest = key.partition("/")
    run, _, rest = rest.partition("/")
    kind = _BATCHED.get(rest)
    poses = split(payload) if kind is not None else None
    if poses is None:
        return None
    return [(f"{root}/{run}/{kind}/{robot}/pose", t, data) for robot, t, data in poses]
