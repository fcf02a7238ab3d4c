"""ROS 2 as rmw_zenoh puts it on Zenoh: key expressions, liveliness tokens, attachments, messages.

Nothing here needs a ROS 2 install.  rmw_zenoh (``ros2/rmw_zenoh``, ``docs/design.md`` and
``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``) writes a topic's samples on

    ``<domain>/<topic without its leading slash>/<pkg>::msg::dds_::<Type>_/RIHS01_<sha256 hex>``

and tells the ROS graph about a node and its endpoints with liveliness tokens

    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/{NN|MP|MS}/<enclave>/<namespace>/<node>``
    ``[/<topic>/<type>/<type hash>/<qos>]``

(every ``/`` inside a name written ``%``, an empty enclave or namespace ``%``).  Each sample
carries an attachment: the publisher's sequence number (from 1) and source time [ns] as i64,
then its GID (the XXH3-128 of its liveliness token, low half first) as a 16-byte sequence, in
zenoh-ext's serialization (33 bytes); a subscriber drops samples without one.  Payloads are CDR
(an encapsulation header, then XCDR1).

The type hashes (RIHS01), CDR and message classes come from ``rosbags`` (its ROS 2 Jazzy type
store), the GIDs from ``xxhash``, the attachment from ``zenoh.ext``: nothing of ROS 2 is
written by hand here but the names and the token layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import xxhash
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Nodetype
from zenoh.ext import Int64, z_serialize

__all__ = [
    "STORE",
    "Qos",
    "attachment",
    "cdr",
    "dds_type",
    "endpoint_token",
    "gid",
    "make",
    "mangle",
    "node_token",
    "stamp",
    "topic_key",
    "type_hash",
    "yaw_quaternion",
    "zenoh_override",
]

#: The ROS 2 Jazzy message types (rosbags' type store): classes, CDR, RIHS01 hashes.
STORE = get_typestore(Stores.ROS2_JAZZY)

ADMIN = "@ros2_lv"


def dds_type(msgtype: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (rmw_zenoh's type name)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The type's RIHS01 hash (``RIHS01_<64 hex>``), from rosbags' type store."""
    return str(STORE.hash_rihs01(msgtype))


def mangle(name: str) -> str:
    """A name as a liveliness token's chunk: every ``/`` written ``%`` (empty: ``%``)."""
    return name.replace("/", "%") if name else "%"


def topic_key(domain: int, topic: str, msgtype: str) -> str:
    """The key expression rmw_zenoh publishes ``topic`` of ``msgtype`` on, in ROS domain ``domain``."""
    return f"{domain}/{topic.strip('/')}/{dds_type(msgtype)}/{type_hash(msgtype)}"


@dataclass(frozen=True)
class Qos:
    """The QoS of an endpoint, as far as a token says it (rmw_zenoh's defaults elided).

    rmw_zenoh's defaults: reliable, volatile, keep last 42, infinite deadline, lifespan and lease.
    """

    depth: int = 10
    transient_local: bool = False
    best_effort: bool = False

    def token(self) -> str:
        """``reliability:durability:history,depth:deadline:lifespan:liveliness`` as in a token."""
        reliability = "2" if self.best_effort else ""
        durability = "1" if self.transient_local else ""
        depth = "" if self.depth == 42 else str(self.depth)
        return f"{reliability}:{durability}:,{depth}:,:,:,,"


def node_token(domain: int, zid: str, node_id: int, namespace: str, name: str, enclave: str = "") -> str:
    """The liveliness token of a ROS node (``NN``)."""
    where = f"{mangle(enclave)}/{mangle(namespace)}/{mangle(name)}"
    return f"{ADMIN}/{domain}/{zid}/{node_id}/{node_id}/NN/{where}"


def endpoint_token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    topic: str,
    msgtype: str,
    qos: Qos,
    enclave: str = "",
) -> str:
    """The liveliness token of a publisher (``kind="MP"``) or a subscription (``"MS"``) of ``topic``."""
    where = f"{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}"
    head = f"{ADMIN}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/{where}"
    return f"{head}/{mangle(topic)}/{mangle(dds_type(msgtype))}/{mangle(type_hash(msgtype))}/{qos.token()}"


def gid(token: str) -> bytes:
    """An entity's GID: XXH3-128 of its liveliness token, the low 64 bits first (little-endian)."""
    return int(xxhash.xxh3_128_intdigest(token.encode())).to_bytes(16, "little")


def attachment(sequence: int, stamp_ns: int, source_gid: bytes) -> bytes:
    """A sample's attachment: i64 sequence number, i64 source time [ns], the 16-byte GID."""
    return bytes(z_serialize((Int64(sequence), Int64(stamp_ns), bytes(source_gid))).to_bytes())


def cdr(msg: Any, msgtype: str) -> bytes:
    """``msg`` in CDR (little-endian, with its encapsulation header)."""
    return bytes(STORE.serialize_cdr(msg, msgtype))


def _zero(desc: tuple) -> Any:
    kind, arg = desc
    if kind == Nodetype.BASE:
        name = arg[0]
        return "" if name == "string" else False if name == "bool" else 0.0 if name.startswith("float") else 0
    if kind == Nodetype.NAME:
        return make(arg)
    sub, count = arg
    if sub[0] == Nodetype.BASE and sub[1][0] != "string":
        name = sub[1][0]
        dtype = np.bool_ if name == "bool" else np.dtype(name)
        return np.zeros(count if kind == Nodetype.ARRAY else 0, dtype=dtype)
    return [_zero(sub) for _ in range(count)] if kind == Nodetype.ARRAY else []


#: each type's fields with their zero values, made once (messages share them: nothing mutates them)
_ZEROS: dict[str, dict[str, Any]] = {}


def make(msgtype: str, **fields: Any) -> Any:
    """A message of ``msgtype`` with ``fields`` given and every other field zero (empty, false)."""
    zeros = _ZEROS.get(msgtype)
    if zeros is None:
        zeros = _ZEROS[msgtype] = {name: _zero(desc) for name, desc in STORE.fielddefs[msgtype][1]}
    if not fields.keys() <= zeros.keys():
        raise TypeError(f"{msgtype} has no field {sorted(fields.keys() - zeros.keys())[0]!r}")
    return STORE.types[msgtype](**{**zeros, **fields})


def stamp(t: float) -> Any:
    """Sim time ``t`` [s] as a ``builtin_interfaces/msg/Time``."""
    ns = int(round(t * 1e9))
    return make("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def yaw_quaternion(theta: float) -> Any:
    """A rotation by ``theta`` [rad] about z as a ``geometry_msgs/msg/Quaternion``."""
    return make("geometry_msgs/msg/Quaternion", z=math.sin(theta / 2), w=math.cos(theta / 2))


def zenoh_override(endpoint: str, auth: dict[str, str] | None) -> str:
    """The ``ZENOH_CONFIG_OVERRIDE`` that points an rmw_zenoh session at ``endpoint``, with ``auth``.

    rmw_zenoh (and zenoh-ros2-sdk) read ``key=json5 value`` pairs separated by ``;``.
    """
    parts = [f'connect/endpoints=["{endpoint}"]']
    if auth is not None:
        parts += [
            f'transport/auth/usrpwd/user="{auth["user"]}"',
            f'transport/auth/usrpwd/password="{auth["password"]}"',
        ]
    return ";".join(parts)
