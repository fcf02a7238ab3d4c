"""A recording as a rosbag2: the ROS 2 topics the bridge publishes, an MCAP bag with its metadata.yaml.

:func:`ros_messages` replays a recording's messages through :class:`platoon.io.ros2_view.RosView`
in the order the run put them (at one sim time: the world's poses, then the tick's clock, then
the commands and decisions of the tick), so the bag holds what a ROS client of the live bridge
(``platoon run --ros2``) would have received; :func:`write_rosbag2` writes them with rosbags'
rosbag2 writer (MCAP storage, ``ros2msg`` schemas, CDR), each at its sim time.  ``ros2 bag info``
and ``ros2 bag play``, Foxglove and mcap-ros2-support read it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos

from platoon.io.recording import Recording
from platoon.io.ros2 import STORE, Qos, cdr
from platoon.io.ros2_view import QOS, RosOut, RosView

__all__ = ["ros_messages", "view_for", "write_rosbag2"]

#: at one sim time, what the live bridge sees first: the poses, then the clock, then the rest
_RANK = {"world": 0, "clock": 1}


def view_for(rec: Recording) -> RosView:
    """The :class:`RosView` of the recorded run (its robots, wheels and scene from its config)."""
    return RosView.for_config(rec.config)


def _inputs(rec: Recording) -> list[tuple[int, int, int, str, dict[str, Any]]]:
    """(log time, rank, order, what, message) of every message the view takes, in the run's order."""
    root = f"platoon/{rec.run}/"
    out = []
    for topic in rec.messages:
        what = topic[len(root) :]
        if not topic.startswith(root) or not RosView.takes(what):
            continue
        rank = _RANK.get(what.split("/")[0], 2)
        for order, (ns, data) in enumerate(rec.messages.raw(topic)):
            try:
                msg = json.loads(data)
            except ValueError:
                continue
            if isinstance(msg, dict):
                out.append((ns, rank, order, what, msg))
    out.sort(key=lambda m: m[:3])
    return out


def ros_messages(rec: Recording) -> Iterator[RosOut]:
    """Every ROS message of the recorded run, as the bridge would have published them."""
    view = view_for(rec)
    yield from view.start()
    for _, _, _, what, msg in _inputs(rec):
        yield from view.take(what, msg)


def write_rosbag2(rec: Recording, out: Path) -> dict[str, int]:
    """Write the recorded run as a rosbag2 (MCAP storage) in the new folder ``out``; counts per topic."""
    counts: dict[str, int] = {}
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns: dict[str, Any] = {}
        for o in ros_messages(rec):
            conn = conns.get(o.topic)
            if conn is None:
                profiles = _qos_profiles(QOS.get(o.topic, Qos()))
                conn = conns[o.topic] = writer.add_connection(
                    o.topic, o.msgtype, typestore=STORE, offered_qos_profiles=profiles
                )
            writer.write(conn, o.stamp_ns, cdr(o.msg, o.msgtype))
            counts[o.topic] = counts.get(o.topic, 0) + 1
    return counts


def _qos_profiles(qos: Qos) -> list[Any]:
    """rosbag2's offered QoS of one publisher: reliable, keep last ``depth``, volatile or transient local."""
    transient_local, depth = qos.transient_local, qos.depth
    forever = {"sec": 2147483647, "nsec": 4294967295}
    profile = {
        "history": 1, "depth": depth, "reliability": 1, "durability": 1 if transient_local else 2,
        "deadline": forever, "lifespan": forever, "liveliness": 1, "liveliness_lease_duration": forever,
        "avoid_ros_namespace_conventions": False,
    }  # fmt: skip
    return parse_qos([profile])  # type: ignore[list-item]
