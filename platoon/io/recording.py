"""MCAP recordings: one channel per key (topic = key), JSON payloads written as received.

``log_time`` is sim time (from the payload's ``t``), and so is ``publish_time``: the Foxglove
SDK's MCAP writer (Rust; why it, not the mcap library's: docs/benchmarks.md, "Design choices,
measured") sets it to the log time.  Recordings made before it carry in ``publish_time`` the wall
time at which the recorder took the message from its queue; nothing reads it.  The run's config
and versions go in as metadata.  Beside the run's own
JSON channels, a recording holds the channels derived for Foxglove by
:class:`platoon.io.scene.SceneBuilder` (``foxglove/tf``, ``foxglove/scene`` in protobuf with
the Foxglove SDK's full descriptors; per-robot JSON ``foxglove/<robot>/...``): it opens in
Foxglove's 3D panel, and the shipped layout fits every run.  Recordings made before that carry
``platoon/<run>/foxglove/tf`` and ``.../scene`` as JSON instead; both read back.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import struct
from collections import defaultdict
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import foxglove
import msgspec
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter
from mcap.exceptions import McapError
from mcap.opcode import Opcode

from platoon.errors import RecordingError
from platoon.io.messages import SCHEMAS, loads, per_robot, schema_for_key

if TYPE_CHECKING:
    from platoon.io.scene import Derived, SceneBuilder

__all__ = ["Recorder", "Recording", "RecordingError", "read_recording", "recorded_counts", "ChannelInfo"]

log = logging.getLogger(__name__)

_GENERIC = {"title": "platoon.Json", "type": "object"}
#: What :func:`~platoon.io.messages.loads` tries first (its fallback, json, reads NaN tokens).
_fast = msgspec.json.Decoder().decode


class FileWriter(Protocol):
    """Whoever else writes a recording's file (:class:`agents.writer.WriterProcess`)."""

    def write(self, key: str, payload: bytes) -> None: ...
    def add_metadata(self, name: str, data: dict[str, str]) -> None: ...
    def flush(self) -> None: ...
    def finish(self) -> None: ...


class Recorder:
    """Writes messages of a run to an MCAP file as they come.

    Parameters
    ----------
    path : path-like
    metadata : dict of str -> dict of str -> str
        Metadata records (name -> string map), e.g. ``{"config": {...}, "versions": {...}}``.
    scene : SceneBuilder, optional
        Derives the Foxglove channels from the messages written (none without it).
    chunk_size : int
        Bytes of messages per MCAP chunk; a hard kill loses at most the chunk being filled.
    keep : Recording, optional
        Also gets every message written (topic, log time, payload) and the metadata: the run as
        its recording will read back, without reading it back.
    apart : FileWriter, optional
        The file written by another (a process of its own, :mod:`agents.writer`), given every
        message and metadata record as it comes (``path`` then None here).  That other holds
        the run: ``keep`` then gets only this recorder (:attr:`Recording.writer`), no message.
    order : mapping of str -> int, optional
        Each key's place among the messages of one instant
        (:meth:`platoon.io.graph.RunGraph.instant_order`; a key not in it comes after those
        that are).  Given it, messages are written in order of sim time, then of that place,
        then as they came: held until the run is ``hold`` [s] of sim time past them.  What
        came in whatever order separate processes' messages come in is then written in one
        order, the same on every engine (a reader going by log time, as Foxglove does, sees
        the same run).  Without it, as they come.
    hold : float
        Sim time [s] a message is held for the messages of its instant still to come.
    """

    def __init__(
        self,
        path: str | Path | None,
        metadata: dict[str, dict[str, str]] | None = None,
        scene: SceneBuilder | None = None,
        chunk_size: int = 32 * 1024,
        keep: Recording | None = None,
        apart: FileWriter | None = None,
        order: Mapping[str, int] | None = None,
        hold: float = 0.0,
    ) -> None:
        self.path = Path(path) if path is not None else None
        self._order = dict(order) if order is not None and apart is None else None
        self._unranked = len(self._order or ())  # a key not in the order: after those that are
        self._hold = hold
        self._waiting: dict[float, list[tuple[int, int, str, bytes, dict[str, Any] | None]]] = {}
        self._times: list[float] = []  # the instants waiting, in order
        self._latest = 0.0  # the latest sim time a message said
        self._seq = 0
        self.keep = keep if apart is None else None
        self.apart = apart
        if keep is not None:
            keep.writer = self
        self._w: MCAPWriter | None = None
        if self.path is not None:
            # A context of its own: a viewer's channels in this process are not recorded twice.
            self._context = foxglove.Context()
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Small chunks: a hard kill loses at most the chunk being written (the writer hands
            # each finished chunk to the file).  One thread: the run's nodes have the cores.
            options = MCAPWriteOptions(
                compression=MCAPCompression.Zstd, chunk_size=chunk_size, compression_threads=0, profile=""
            )
            self._w = foxglove.open_mcap(
                self.path, allow_overwrite=True, context=self._context, writer_options=options
            )
        self._channels: dict[str, foxglove.Channel] = {}
        self._t = 0.0
        self._scene = scene
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    def _new(self, topic: str, encoding: str, name: str, schema_enc: str, data: bytes) -> foxglove.Channel:
        """The channel of ``topic``, made (and its schema; the writer writes each schema once)."""
        schema = foxglove.Schema(name=name, encoding=schema_enc, data=data)
        channel = foxglove.Channel(topic, message_encoding=encoding, schema=schema, context=self._context)
        self._channels[topic] = channel
        return channel

    def _channel(self, topic: str) -> foxglove.Channel:
        channel = self._channels.get(topic)
        if channel is None:
            schema = SCHEMAS.get(schema_for_key(topic) or "", _GENERIC)
            channel = self._new(topic, "json", schema["title"], "jsonschema", json.dumps(schema).encode())
        return channel

    def _derived_channel(self, d: Derived) -> foxglove.Channel:
        channel = self._channels.get(d.topic)
        if channel is None:
            channel = self._new(d.topic, d.encoding, d.schema.name, d.schema.encoding, bytes(d.schema.data))
        return channel

    @property
    def decodes(self) -> bool:
        """Whether :meth:`write` uses a message's decoded form (not when another writes and holds)."""
        return self._w is not None or self.keep is not None

    def write(self, key: str, payload: bytes, msg: dict[str, Any] | None = None) -> None:
        """Record one message of ``key`` exactly as received; ``msg`` is its decoded form.

        A ``world/poses`` or ``camera/poses`` message goes in as the messages it holds, one per
        robot on its ``world/<robot>/pose`` or ``camera/<robot>/pose`` channel (the bytes of each
        as they are in the message; ``t`` of each its own), as recordings always had them.
        """
        if self.apart is not None:
            self.apart.write(key, payload)
            if self._w is None and self.keep is None:
                return  # the other writer splits, derives and holds: nothing to do here
        if self._order is None:
            self._write(key, payload, msg)
            return
        t = msg.get("t") if msg is not None else None
        if t.__class__ is float and t - t == 0.0:  # (a finite float: nearly every message)
            at = t
        elif isinstance(t, (int, float)) and math.isfinite(t):
            at = float(t)
        else:
            at = self._latest  # (a message of no time: the time the run is at)
        waiting = self._waiting.get(at)
        if waiting is None:
            waiting = self._waiting[at] = []
            bisect.insort(self._times, at)
        self._seq += 1
        waiting.append((self._order.get(key, self._unranked), self._seq, key, payload, msg))
        if at > self._latest:
            self._latest = at
            self._release(at - self._hold)

    def _release(self, before: float) -> None:
        """Every message of an instant before ``before`` [s] written, in the order of ``order``."""
        n = bisect.bisect_left(self._times, before)
        for at in self._times[:n]:
            self._t = at
            waiting = self._waiting.pop(at)
            waiting.sort()  # (rank, seq) are unique: no message is compared
            for _, _, key, payload, msg in waiting:
                self._write(key, payload, msg)
        del self._times[:n]

    def _write(self, key: str, payload: bytes, msg: dict[str, Any] | None) -> None:
        poses = per_robot(key, payload)
        if poses is not None:
            held = self.keep is not None and self.keep.as_decoded
            each = _poses_of(msg, poses) if held else [None] * len(poses)
            for (topic, at, data), pose in zip(poses, each):
                self._add(topic, at, data, pose)
        else:
            self._add(key, msg.get("t") if msg is not None else None, payload, msg)
        if self._scene is not None and self._w is not None:
            for d in self._scene.feed(key, msg):
                self._derived_channel(d).log(d.payload, log_time=d.log_ns)

    def _add(self, topic: str, t: Any, payload: bytes, msg: dict[str, Any] | None) -> None:
        if isinstance(t, (int, float)) and math.isfinite(t):
            self._t = float(t)
        log_ns = int(round(self._t * 1e9))
        if self._w is not None:
            self._channel(topic).log(payload, log_time=log_ns)
        if self.keep is not None:
            self.keep.messages.add(topic, log_ns, payload, msg if self.keep.as_decoded else None)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """One more metadata record (before :meth:`finish`), e.g. what only the run's end knows."""
        if self._w is not None:
            self._w.write_metadata(name, data)
        if self.keep is not None:
            self.keep.metadata[name] = dict(data)
        if self.apart is not None:
            self.apart.add_metadata(name, data)

    def flush(self) -> None:
        """Nothing more to write for now: what is gathered for the file's own process goes to it."""
        if self.apart is not None:
            self.apart.flush()

    def finish(self) -> None:
        """Write the summary and footer and close the file (its own process: wait for it to)."""
        self._release(math.inf)
        if self._w is not None:
            self._w.close()
            self._w = None
        if self.apart is not None:
            self.apart.finish()


@dataclass(frozen=True)
class ChannelInfo:
    """A recorded channel: its message encoding and schema (name, encoding, data)."""

    encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes


class _Messages(Mapping):
    """Topic -> [(log_time, message, payload)], each topic's JSON decoded when first asked for.

    A long run holds hundreds of thousands of messages; a report needs a few topics of them.
    On a JSON channel a payload that is not JSON is left out of the decoded list; on any other
    channel (protobuf) every message is there, with ``None`` for its decoded form.
    """

    def __init__(self) -> None:
        self._raw: dict[str, list[tuple[int, bytes]]] = {}
        self._decoded: dict[str, list[tuple[int, Any, bytes]]] = {}
        # Messages added with their decoded form (a recording kept as it is written): while every
        # message of a topic came so, its decoded list needs no decoding.
        self._given: dict[str, list[tuple[int, Any, bytes]]] = {}
        self.encodings: dict[str, str] = {}

    def add(self, topic: str, log_time: int, data: bytes, msg: dict[str, Any] | None = None) -> None:
        """One message; ``msg``, if given, is ``data`` decoded (a JSON object)."""
        raw = self._raw.setdefault(topic, [])
        raw.append((log_time, data))
        given = self._given.get(topic)
        if msg is not None and (given is not None or len(raw) == 1):
            if given is None:
                given = self._given[topic] = []
            given.append((log_time, msg, data))
        elif given is not None:
            del self._given[topic]  # one came undecoded: the topic is decoded when asked for

    def raw_list(self, topic: str) -> list[tuple[int, bytes]]:
        """The list ``topic``'s messages go to (made, empty, if it has none yet)."""
        return self._raw.setdefault(topic, [])

    def raw(self, topic: str) -> list[tuple[int, bytes]]:
        """Every message of ``topic`` as (log_time, payload), whatever its encoding."""
        return self._raw[topic]

    def __getitem__(self, topic: str) -> list[tuple[int, Any, bytes]]:
        out = self._decoded.get(topic)
        if out is None:
            given = self._given.get(topic)
            if (
                given is not None
                and len(given) == len(self._raw[topic])
                and self.encodings.get(topic, "json") == "json"
            ):
                self._decoded[topic] = given
                return given
            if self.encodings.get(topic, "json") != "json":
                out = [(lt, None, data) for lt, data in self._raw[topic]]
            else:
                try:  # in one go: every message is JSON msgspec reads, as a run's are
                    out = [(lt, _fast(data), data) for lt, data in self._raw[topic]]
                except msgspec.DecodeError:
                    out = []
                    for lt, data in self._raw[topic]:
                        try:
                            out.append((lt, loads(data), data))
                        except ValueError:
                            continue  # not JSON: not a message of ours
            self._decoded[topic] = out
        return out

    def decoded(self, topic: str) -> bool:
        """Whether ``topic``'s decoded list is at hand (asked for before, or given as written)."""
        given = self._given.get(topic)
        return topic in self._decoded or (given is not None and len(given) == len(self._raw[topic]))

    def __iter__(self) -> Iterator[str]:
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
    #: topic -> its encoding and schema, as recorded
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    #: a recording held in memory as it is written: its writer (None once read back from a file)
    writer: Recorder | None = None
    #: held as written: whether each message keeps the decoded form it was written with (its
    #: topic then needs no decoding; else only its bytes are held: fewer objects for a long run)
    as_decoded: bool = True

    def topic(self, suffix: str) -> list[dict[str, Any]]:
        """Decoded messages of the topic ``platoon/<run>/<suffix>``."""
        name = self.find(suffix)
        return [m for _, m, _ in self.messages[name] if isinstance(m, dict)] if name is not None else []

    def find(self, suffix: str) -> str | None:
        """The topic ``platoon/<run>/<suffix>`` (None: the recording has none)."""
        return next((t for t in self.messages if t.split("/", 2)[-1] == suffix), None)

    def robots(self, kind: str) -> list[str]:
        """Robots with a ``<kind>/<robot>`` topic (``"cmd"``, ``"mpc"``): leader, then f1, f2, ..."""
        names = {
            parts[3] for parts in (t.split("/") for t in self.messages) if len(parts) > 3 and parts[2] == kind
        }
        return sorted(names, key=lambda n: (n != "leader", int(n[1:]) if n[1:].isdigit() else 0, n))

    @property
    def run(self) -> str:
        """The run id, from the metadata (recordings before it: from the topics)."""
        run = self.metadata.get("config", {}).get("run")
        if run:
            return run
        return next((t.split("/")[1] for t in self.messages if t.startswith("platoon/")), "")

    @property
    def nodes(self) -> dict[str, dict[str, Any]]:
        """Provenance: per robot (``f1``, ``leader``) or node (``world``), ``{"kind", "version", "command"}``.

        From the ``nodes`` metadata record; a recording cut short has none, and then the
        ``node/<node>`` messages say what they can (nodes that sent none are missing).
        Recordings before provenance: empty.
        """
        raw = self.metadata.get("nodes")
        if raw:
            return {k: json.loads(v) for k, v in raw.items()}
        out: dict[str, dict[str, Any]] = {}
        for topic in self.messages:
            parts = topic.split("/")
            if len(parts) == 4 and parts[2] == "node":
                for m in self.topic(f"node/{parts[3]}"):
                    out[m.get("robot") or m.get("node") or parts[3]] = m
        return out

    @property
    def config(self) -> dict[str, Any]:
        """The run's config as recorded (nested sections)."""
        raw = self.metadata.get("config", {}).get("toml_json")
        return json.loads(raw) if raw else {}


#: A record's opcode and length; a Message record's header (channel, sequence, log and publish time).
_RECORD = struct.Struct("<BQ")
_HEADED = struct.Struct(
    "<BQHIQ"
)  # a record's opcode and length, then a Message's channel, sequence, log time
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05


_CHUNK = struct.Struct("<QQQII")  # start and end time, uncompressed size and crc, compression length
#: Records read by the mcap library's own classes (the rest are skipped: indexes, statistics).
_LIBRARY_READS = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.DATA_END, Opcode.FOOTER)


def _records(data: bytes, start: int, end: int, take: Any, lists: dict[int, list]) -> None:
    """The records of ``data[start:end]`` in order, a chunk's records in turn.

    A Message goes to the list of its channel in ``lists`` (as (log time, payload)), a record of
    :data:`_LIBRARY_READS` (read by the mcap library) to ``take``.  A record that runs past
    ``end`` raises ``struct.error`` (a file cut short).
    """
    from io import BytesIO

    import zstandard
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, DataEnd, Footer, Metadata, Schema

    readers: dict[int, Any] = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
               Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer}  # fmt: skip
    head, headed, chunk = _RECORD.unpack_from, _HEADED.unpack_from, _CHUNK.unpack_from
    i, last = start, end - _HEADED.size  # up to last, a record's header and a Message's read in one go
    while i < end:
        if i <= last:
            op, length, cid, _, log_time = headed(data, i)  # the last three: a Message's (else unused)
        else:
            op, length = head(data, i)
        body = i + 9
        i = body + length
        if i > end:
            raise struct.error("a record runs past the end")
        if op == Opcode.MESSAGE:
            lists[cid].append((log_time, data[body + 22 : i]))
        elif op == Opcode.CHUNK:
            _, _, size, _, n = chunk(data, body)
            compression = data[body + 32 : body + 32 + n].decode()
            (length,) = struct.unpack_from("<Q", data, body + 32 + n)
            inner = data[body + 40 + n : body + 40 + n + length]
            if compression == "zstd":
                inner = zstandard.decompress(inner, size)
            elif compression:
                raise McapError(f"chunks compressed with {compression!r} are not read here")
            _records(inner, 0, len(inner), take, lists)
        elif op in _LIBRARY_READS:
            take(readers[op].read(ReadDataStream(BytesIO(data[body:i]))))
            if op == Opcode.FOOTER:
                return


def _poses_of(msg: dict[str, Any] | None, poses: list[tuple[str, float, bytes]]) -> list[Any]:
    """The decoded pose of each of ``poses`` (a message's, split), from ``msg``; None where unknown."""
    got = msg.get("poses") if msg is not None else None
    if isinstance(got, list) and len(got) == len(poses):
        if all(isinstance(p, dict) and p.get("t") == at and topic.split("/")[-2] == p.get("robot")
               for p, (topic, at, _) in zip(got, poses)):  # fmt: skip
            return got
    return [None] * len(poses)


def read_recording(path: str | Path) -> Recording:
    """Read every message and metadata record of an MCAP file, in file order.

    Records are streamed, so a file cut short (a killed recorder: no summary, no footer, maybe
    half a record) is read as far as it goes and marked ``truncated``.  A missing file or one
    that is not MCAP raises :class:`RecordingError`.  Records are found, and Messages and
    chunks read, from the file's bytes here (a run holds a hundred thousand messages and tens of
    thousands of index records: the mcap library's reader takes a second over them); schemas,
    channels, metadata and the end by the library's own record classes.
    """
    from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
    from zstandard import ZstdError

    # What a file cut short or damaged raises; anything else is a bug of ours and goes up.
    damaged = (McapError, ZstdError, struct.error, UnicodeDecodeError)

    path = Path(path)
    rec = Recording(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from None
    # Each channel's list of messages (a message of a channel never declared: under "").
    lists: dict[int, list] = defaultdict(lambda: rec.messages.raw_list(""))
    schemas: dict[int, Schema] = {}
    state = {"ended": False}

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            lists[record.id] = rec.messages.raw_list(record.topic)
            sch = schemas.get(record.schema_id)
            rec.channels[record.topic] = ChannelInfo(
                record.message_encoding,
                sch.name if sch else "",
                sch.encoding if sch else "",
                bytes(sch.data) if sch else b"",
            )
            rec.messages.encodings[record.topic] = record.message_encoding
        elif isinstance(record, Message):
            lists[record.channel_id].append((record.log_time, bytes(record.data)))
        elif isinstance(record, Metadata):
            rec.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, (DataEnd, Footer)):
            state["ended"] = True

    with f:
        data = f.read()
    if data[:8] != b"\x89MCAP0\r\n":
        raise RecordingError(f"{path}: not an MCAP file")
    try:
        _records(data, 8, len(data), take, lists)
    except damaged as exc:  # a cut-off or damaged record ends the readable part
        log.debug("%s: readable up to a %s", path, type(exc).__name__)
        state["ended"] = False
    rec.truncated = not state["ended"]
    return rec


def recorded_counts(path: str | Path) -> dict[str, int] | None:
    """The messages the recorder wrote, per key (its ``received`` record); None if it has none.

    Read from the file's summary (the library's metadata index), not its messages: a finished
    file answers in milliseconds.  A file cut short, or one recorded before the record was
    kept, has none.
    """
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for meta in make_reader(f).iter_metadata():
                if meta.name == "received":
                    return {k: int(v) for k, v in meta.metadata.items()}
    except (OSError, McapError, ValueError, struct.error):
        return None
    return None
