"""Play a recording back onto Zenoh at its recorded pace, like a bag player.

Options a bag player is asked for: a start and an end (sim time), topic filters, looping, and a
Foxglove view of what is played.  The Foxglove scene is derived again from the played world
poses (whatever the filters say), so old and new recordings show alike.
"""

from __future__ import annotations

import fnmatch
import json
import time
from collections.abc import Callable, Iterable
from typing import Any

from platoon.io.bus import free_port, open_router
from platoon.io.recording import Recording

__all__ = ["play", "select"]


def _derived(topic: str) -> bool:
    """Whether ``topic`` is a channel the recorder derived (new and old names)."""
    return topic.startswith("foxglove/") or "/foxglove/" in topic


def select(
    rec: Recording, *, start: float | None = None, end: float | None = None, topics: Iterable[str] = ()
) -> list[tuple[int, str, bytes, bool]]:
    """The recording's messages to play, in log-time order: (log_ns, topic, payload, shown).

    Messages outside ``start`` .. ``end`` [s] are left out; ``shown`` says whether the topic
    matches one of ``topics`` (fnmatch on the whole key, ``*`` crossing ``/``; none: all).
    """
    patterns = list(topics)
    lo = -1 if start is None else int(round(start * 1e9))
    hi = None if end is None else int(round(end * 1e9))
    out = []
    for topic in rec.messages:
        shown = not patterns or any(fnmatch.fnmatchcase(topic, p) for p in patterns)
        for lt, data in rec.messages.raw(topic):
            if lt >= lo and (hi is None or lt <= hi):
                out.append((lt, topic, data, shown))
    out.sort(key=lambda m: m[0])
    return out


def play(
    rec: Recording,
    *,
    rate: float = 1.0,
    listen: str | None = None,
    announce: Callable[[str], None] | None = None,
    settle: float = 0.5,
    start: float | None = None,
    end: float | None = None,
    topics: Iterable[str] = (),
    loop: bool = False,
    foxglove: tuple[str, int] | None = None,
    on_viewer: Callable[[str], None] | None = None,
    wait_for_subscribers: float = 0.0,
    ros2: int | None = None,
) -> int:
    """Publish the recorded messages on their keys, spaced by sim time / ``rate`` (0: no pause).

    Opens a router on ``listen`` (default a free loopback port) that other nodes connect to;
    waits ``settle`` seconds for them first.  ``foxglove`` (host, port) also serves what is
    played to Foxglove, with the derived scene.  ``loop`` plays again from the start until
    interrupted.  ``wait_for_subscribers`` [s]: first wait, at most that long, until some
    subscriber matches one of the keys to be played (no one listening: nothing is lost).
    ``ros2`` (a ROS domain) also publishes the run's ROS 2 topics as the bridge does
    (:class:`_Ros`).  Returns the number of messages published (the platoon's keys).
    """
    msgs = select(rec, start=start, end=end, topics=topics)
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    session = open_router(endpoint, timestamped=ros2 is not None)
    view = None
    ros = None
    published = 0
    try:  # from the router's opening on: whatever happens next, it is closed
        if announce is not None:
            announce(endpoint)
        view = _View(rec, foxglove) if foxglove is not None else None
        if view is not None and on_viewer is not None:
            on_viewer(view.url)
        ros = _Ros(rec, session, ros2) if ros2 is not None else None
        pubs: dict[str, Any] = {}
        if wait_for_subscribers > 0:
            for topic in sorted({topic for _, topic, _, shown in msgs if shown}):
                pubs[topic] = session.declare_publisher(topic)
            # ROS subscribers count too (--ros2): the publishers of every ROS topic, declared now
            waited = list(pubs.values()) + (ros.publishers() if ros is not None else [])
            deadline = time.monotonic() + wait_for_subscribers
            while time.monotonic() < deadline and not any(p.matching_status.matching for p in waited):
                time.sleep(0.02)
        time.sleep(settle)
        while True:
            if view is not None:
                view.restart()
            if ros is not None:
                ros.restart()
            t0_wall = time.monotonic()
            t0_log = msgs[0][0] if msgs else 0
            for lt, topic, data, shown in msgs:
                if rate > 0:
                    pause = t0_wall + (lt - t0_log) / 1e9 / rate - time.monotonic()
                    if pause > 0:
                        time.sleep(pause)
                if view is not None:
                    view.show(lt, topic, data, shown)
                if ros is not None:
                    ros.show(topic, data)
                if not shown:
                    continue
                pub = pubs.get(topic)
                if pub is None:
                    pub = pubs[topic] = session.declare_publisher(topic)
                pub.put(data)
                published += 1
            if not loop or not msgs:
                break
        for pub in pubs.values():
            pub.undeclare()
        return published
    finally:
        if view is not None:
            view.stop()
        if ros is not None:
            ros.node.close()
        session.close()


class _View:
    """A Foxglove server showing what the player plays."""

    def __init__(self, rec: Recording, address: tuple[str, int]) -> None:
        from platoon.io.live import LiveServer

        self.rec = rec
        self.server = LiveServer(address[0], address[1], f"platoon replay {rec.path.name}")
        self.url = self.server.url
        self.scene: Any = None

    def restart(self) -> None:
        """A fresh scene for a (new) pass through the recording."""
        from platoon.io.scene import SceneBuilder

        self.scene = SceneBuilder.for_config(self.rec.config)

    def show(self, log_ns: int, topic: str, data: bytes, shown: bool) -> None:
        """Serve one played message (if ``shown``), and what the scene derives from it."""
        import foxglove

        self.server.broadcast_time(log_ns)
        if _derived(topic):
            return  # derived again below, from the poses
        info = self.rec.channels.get(topic)
        try:
            msg = json.loads(data)
        except ValueError:
            msg = None
        channels = self.server.channels
        if shown and info is not None and info.encoding == "json":
            schema = foxglove.Schema(name=info.schema_name, encoding=info.schema_encoding, data=info.schema)
            channels.get(topic, schema, "json").log(data, log_time=log_ns)
        for d in self.scene.feed(topic, msg if isinstance(msg, dict) else None):
            channels.derived(d).log(d.payload, log_time=d.log_ns)

    def stop(self) -> None:
        """Stop serving."""
        self.server.stop()


class _Ros:
    """The ROS 2 topics of what the player plays, as the bridge publishes them (``--ros2``)."""

    def __init__(self, rec: Recording, session: Any, domain: int) -> None:
        # The ros2 extra (rosbags, xxhash): loaded only by a player asked for ROS 2.
        from platoon.io.ros2_bus import RosNode

        self.rec, self.root = rec, f"platoon/{rec.run}/"
        self.node = RosNode(session, domain, "platoon_replay")
        self.view: Any = None

    def publishers(self) -> list[Any]:
        """The Zenoh publishers of every ROS topic of the run (declared now; not the transient-local one)."""
        from platoon.io.ros2_view import RosView

        pubs = [self.node.publisher(t, ty) for t, ty in RosView.for_config(self.rec.config).topics.items()]
        return [p.zenoh for p in pubs if not p.qos.transient_local]

    def restart(self) -> None:
        """A fresh view for a (new) pass through the recording; ``/tf_static`` first."""
        from platoon.io.ros2_view import RosView

        self.view = RosView.for_config(self.rec.config)
        self.node.publish(self.view.start())

    def show(self, topic: str, data: bytes) -> None:
        """One played message of the run: the ROS messages it makes due, published."""
        if not topic.startswith(self.root):
            return
        try:
            msg = json.loads(data)
        except ValueError:
            return
        if isinstance(msg, dict):
            self.node.publish(self.view.take(topic[len(self.root) :], msg))
