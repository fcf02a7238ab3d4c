"""MCAP recordings: one channel per key (topic = key), JSON payloads written as received.

``log_time`` is sim time (from the payload's ``t``); ``publish_time`` is the wall time at which
the recorder took the message from its queue (it drains the queue every 10 ms, so within about
that of its arrival).  The run's config and versions go in as metadata.  Derived
Foxglove channels (``foxglove.FrameTransform`` per robot pose, one ``foxglove.SceneUpdate``
drawing every robot as a box locked to its frame) make a recording open in Foxglove's 3D panel.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from platoon.errors import RecordingError
from platoon.io.messages import SCHEMAS, conforms, schema_for_key

__all__ = ["Recorder", "Recording", "RecordingError", "read_recording", "FOXGLOVE_SCHEMAS"]

_OBJ = {"type": "object"}
FOXGLOVE_SCHEMAS = {
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform",
        "type": "object",
        "properties": {
            "timestamp": _OBJ,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _OBJ,
            "rotation": _OBJ,
        },
    },
    "foxglove.SceneUpdate": {
        "title": "foxglove.SceneUpdate",
        "type": "object",
        "properties": {"deletions": {"type": "array"}, "entities": {"type": "array"}},
    },
}
_GENERIC = {"title": "platoon.Json", "type": "object"}
_COLORS = [(0.9, 0.3, 0.2), (0.2, 0.5, 0.9), (0.2, 0.7, 0.3), (0.9, 0.7, 0.1), (0.6, 0.3, 0.8)]


def _stamp(t: float) -> dict[str, int]:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


class Recorder:
    """Writes messages of a run to an MCAP file as they come.

    Parameters
    ----------
    path : path-like
    metadata : dict of str -> dict of str -> str
        Metadata records (name -> string map), e.g. ``{"config": {...}, "versions": {...}}``.
    tf_topic, scene_topic : str, optional
        Where to write Foxglove transforms and scene entities derived from world poses.
    tf_period : float
        Least sim time [s] between two derived transforms of one robot (0: every pose).
    chunk_size : int
        Bytes of messages per MCAP chunk; a hard kill loses at most the chunk being filled.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, dict[str, str]] | None = None,
        tf_topic: str | None = None,
        scene_topic: str | None = None,
        tf_period: float = 0.0,
        chunk_size: int = 32 * 1024,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        # Small chunks: a hard kill loses at most the chunk being written.
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="platoon")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq = 0
        self._t = 0.0
        self._tf_topic, self._scene_topic = tf_topic, scene_topic
        self._scene_robots: set[str] = set()
        self._tf_period = tf_period
        self._tf_last: dict[str, float] = {}
        for name, data in (metadata or {}).items():
            self._w.add_metadata(name, data)
        self.count = 0

    def _schema(self, name: str, body: dict) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._w.register_schema(name=name, encoding="jsonschema", data=json.dumps(body).encode())
            self._schemas[name] = sid
        return sid

    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if schema in SCHEMAS:
                sid = self._schema(SCHEMAS[schema]["title"], SCHEMAS[schema])
            elif schema in FOXGLOVE_SCHEMAS:
                sid = self._schema(schema, FOXGLOVE_SCHEMAS[schema])
            else:
                sid = self._schema(_GENERIC["title"], _GENERIC)
            cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def write(
        self, key: str, payload: bytes, msg: dict[str, Any] | None = None, wall_ns: int | None = None
    ) -> None:
        """Record one message of ``key`` exactly as received; ``msg`` is its decoded form."""
        wall_ns = time.time_ns() if wall_ns is None else wall_ns
        if msg is not None and isinstance(msg.get("t"), (int, float)) and math.isfinite(msg["t"]):
            self._t = float(msg["t"])
        log_ns = int(round(self._t * 1e9))
        cid = self._channel(key, schema_for_key(key) or "")
        self._w.add_message(cid, log_ns, payload, wall_ns, self._seq)
        # Hand each finished chunk to the OS at once, so a hard kill loses at most the chunk
        # being filled.
        self._file.flush()
        self._seq += 1
        self.count += 1
        if (
            msg is not None
            and self._tf_topic
            and key.endswith("/pose")
            and "/world/" in key
            and self._tf_due(msg)
            and conforms(msg, SCHEMAS["pose"])
        ):
            self._tf_last[str(msg.get("robot"))] = msg["t"]
            self._foxglove(self._tf_topic, msg, log_ns, wall_ns)

    def _tf_due(self, msg: dict[str, Any]) -> bool:
        last = self._tf_last.get(str(msg.get("robot")))
        t = msg.get("t")
        return (
            last is None or not isinstance(t, (int, float)) or t - last >= self._tf_period - 1e-9 or t < last
        )

    def _foxglove(self, tf_topic: str, msg: dict[str, Any], log_ns: int, wall_ns: int) -> None:
        robot = str(msg.get("robot", "robot"))
        th = float(msg["theta"])
        tf = {
            "timestamp": _stamp(msg["t"]),
            "parent_frame_id": "world",
            "child_frame_id": robot,
            "translation": {"x": msg["x"], "y": msg["y"], "z": 0.0},
            "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(th / 2), "w": math.cos(th / 2)},
        }
        cid = self._channel(tf_topic, "foxglove.FrameTransform")
        self._w.add_message(cid, log_ns, json.dumps(tf).encode(), wall_ns, self._seq)
        self._seq += 1
        if self._scene_topic and robot not in self._scene_robots:
            self._scene_robots.add(robot)
            r, g, b = _COLORS[len(self._scene_robots) % len(_COLORS)]
            entity = {
                "timestamp": _stamp(msg["t"]),
                "frame_id": robot,
                "id": robot,
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": True,
                "metadata": [],
                "arrows": [],
                "spheres": [],
                "cylinders": [],
                "lines": [],
                "triangles": [],
                "texts": [
                    {
                        "pose": {
                            "position": {"x": 0, "y": 0, "z": 0.06},
                            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                        },
                        "billboard": True,
                        "font_size": 12,
                        "scale_invariant": True,
                        "color": {"r": 1, "g": 1, "b": 1, "a": 1},
                        "text": robot,
                    }
                ],
                "models": [],
                "cubes": [
                    {
                        "pose": {
                            "position": {"x": 0, "y": 0, "z": 0.02},
                            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                        },
                        "size": {"x": 0.07, "y": 0.053, "z": 0.04},
                        "color": {"r": r, "g": g, "b": b, "a": 1},
                    }
                ],
            }
            cid = self._channel(self._scene_topic, "foxglove.SceneUpdate")
            self._w.add_message(
                cid, log_ns, json.dumps({"deletions": [], "entities": [entity]}).encode(), wall_ns, self._seq
            )
            self._seq += 1

    def finish(self) -> None:
        """Write the summary and footer and close the file."""
        self._w.finish()
        self._file.close()


class _Messages(Mapping):
    """Topic -> [(log_time, message, payload)], each topic's JSON decoded when first asked for.

    A long run holds hundreds of thousands of messages; a report needs a few topics of them.
    """

    def __init__(self) -> None:
        self._raw: dict[str, list[tuple[int, bytes]]] = {}
        self._decoded: dict[str, list[tuple[int, dict[str, Any], bytes]]] = {}

    def add(self, topic: str, log_time: int, data: bytes) -> None:
        self._raw.setdefault(topic, []).append((log_time, data))

    def __getitem__(self, topic: str) -> list[tuple[int, dict[str, Any], bytes]]:
        out = self._decoded.get(topic)
        if out is None:
            out = []
            for lt, data in self._raw[topic]:
                try:
                    out.append((lt, json.loads(data), data))
                except ValueError:
                    continue  # not JSON: not a message of ours
            self._decoded[topic] = out
        return out

    def __iter__(self):
        return iter(self._raw)

    def __len__(self) -> int:
        return len(self._raw)


@dataclass
class Recording:
    """A recording read back: messages by topic, metadata, and whether it was cut short."""

    path: Path
    messages: _Messages = field(default_factory=_Messages)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False

    def topic(self, suffix: str) -> list[dict[str, Any]]:
        """Decoded messages of the topic ``platoon/<run>/<suffix>``."""
        for topic in self.messages:
            if topic.split("/", 2)[-1] == suffix:
                return [m for _, m, _ in self.messages[topic]]
        return []

    def robots(self, kind: str) -> list[str]:
        """Robots with a ``<kind>/<robot>`` topic (``"cmd"``, ``"mpc"``): leader, then f1, f2, ..."""
        names = {
            parts[3] for parts in (t.split("/") for t in self.messages) if len(parts) > 3 and parts[2] == kind
        }
        return sorted(names, key=lambda n: (n != "leader", int(n[1:]) if n[1:].isdigit() else 0, n))

    @property
    def run(self) -> str:
        """The run id, from the topics."""
        for topic in self.messages:
            return topic.split("/")[1]
        return ""

    @property
    def config(self) -> dict[str, Any]:
        """The run's config as recorded (nested sections)."""
        raw = self.metadata.get("config", {}).get("toml_json")
        return json.loads(raw) if raw else {}


def read_recording(path: str | Path) -> Recording:
    """Read every message and metadata record of an MCAP file, in file order.

    Records are streamed, so a file cut short (a killed recorder: no summary, no footer, maybe
    half a record) is read as far as it goes and marked ``truncated``.  A missing file or one
    that is not MCAP raises :class:`RecordingError`.
    """
    from mcap.records import Channel, DataEnd, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    path = Path(path)
    rec = Recording(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
    channels: dict[int, str] = {}
    ended = False
    with f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{path}: not an MCAP file")
        f.seek(0)
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    rec.messages.add(channels.get(record.channel_id, ""), record.log_time, bytes(record.data))
                elif isinstance(record, Metadata):
                    rec.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, (DataEnd, Footer)):
                    ended = True
        except Exception:  # noqa: BLE001 - a cut-off record ends the readable part
            ended = False
    rec.truncated = not ended
    return rec
