"""Every key and message of a run, in one place.

Keys live under ``platoon/<run>/``:

================================================  ============  ==================================
key                                               schema        published by
================================================  ============  ==================================
``world/<robot>/pose``                            ``pose``      world: ground truth, every substep
``world/events``                                  ``event``     world: collisions, watchdog brakes
``world/done``                                    ``done``      world: the run is over
``control/stop``                                  ``stop``      launcher: brake all and end the run
``control/brake``                                 ``brake``     launcher: these robots stand, the run goes on
``config``                                        (queryable)   launcher: the run's config and its hash
``camera/<robot>/pose``                           ``pose``      camera: observed pose, ``t`` = capture
``camera/ready``                                  ``ready``     camera: all frames due by ``t`` sent
``cmd/<robot>``                                   ``command``   controller / leader: wheel speeds
``mpc/<robot>/diagnostics``                       ``diagnostics`` controller
``clock``                                         ``clock``     world: tick ``n`` begins at ``t``
``timing/world``                                  ``timing``    world: wall stamps of each tick
``alive/<node>``                                  (liveliness)  every node, a Zenoh liveliness token
``viewer``                                        ``viewer``    viewer: where Foxglove connects
================================================  ============  ==================================

The channels derived for Foxglove (``foxglove/tf``, ``foxglove/scene``, ``foxglove/<robot>/gap``,
``.../wheels``, ``.../status``) are not keys of the bus: the recorder and the viewer make them,
with the same names in every run (see :mod:`platoon.io.scene`).

Payloads are compact JSON with sorted keys, so equal messages are equal bytes.  Sim time ``t`` is
in seconds; no wall time appears in world, camera or command payloads.  Wall time lives in
``timing/world`` and in diagnostics (``step_start``), both read from ``time.monotonic()``
(CLOCK_MONOTONIC, one clock for every process of a machine), for latency measurements.
"""

from __future__ import annotations

import json
import math
from typing import Any

from platoon.errors import UsageError
from platoon.problem.chain import robot_names

__all__ = [
    "Keys",
    "SCHEMAS",
    "encode",
    "decode",
    "schema_for_key",
    "robot_names",
    "parse",
    "conforms",
    "MAX_PAYLOAD",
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
        """Ground truth of ``robot``."""
        return f"{self.root}/world/{robot}/pose"

    def camera_pose(self, robot: str) -> str:
        """Observed pose of ``robot``."""
        return f"{self.root}/camera/{robot}/pose"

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

    @property
    def events(self) -> str:
        """Collisions, watchdog brakes, stops."""
        return f"{self.root}/world/events"

    @property
    def done(self) -> str:
        """The world's last word."""
        return f"{self.root}/world/done"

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
    "event": {
        "title": "platoon.Event",
        "type": "object",
        "required": ["t", "kind"],
        "properties": {"t": _NUM, "kind": {"type": "string"}, "robots": {"type": "array"}},
    },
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
    "done": {
        "title": "platoon.Done",
        "type": "object",
        "required": ["t", "tick", "reason"],
        "properties": {"t": _NUM, "tick": _INT, "reason": {"type": "string"}},
    },
}


def encode(msg: dict[str, Any]) -> bytes:
    """Compact, key-sorted JSON: equal messages are equal bytes."""
    return json.dumps(msg, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def decode(payload: bytes) -> dict[str, Any]:
    """JSON object from bytes; ValueError if it is not one."""
    msg = json.loads(payload)
    if not isinstance(msg, dict):
        raise ValueError("payload is not a JSON object")
    return msg


def schema_for_key(key: str) -> str | None:
    """Name of the schema for a key of a run, from its shape; None for unknown keys."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "platoon":
        return None
    rest = parts[2:]
    if rest[-1] == "pose" and rest[0] in ("world", "camera"):
        return "pose"
    if rest[0] == "cmd":
        return "command"
    if rest[0] == "mpc" and rest[-1] == "diagnostics":
        return "diagnostics"
    return {
        ("clock",): "clock",
        ("camera", "ready"): "ready",
        ("world", "events"): "event",
        ("world", "done"): "done",
        ("control", "stop"): "stop",
        ("control", "brake"): "brake",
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
