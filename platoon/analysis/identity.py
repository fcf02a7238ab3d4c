"""Two recordings of one run compared channel by channel: the same bytes, but for machine time.

A run's recording is a function of its config and seed on either engine (processes or local), but
for what the machine's clock puts in: the world's ``timing/world`` stamps, the ``command`` line
of each ``node/*`` message, the diagnostics' ``solve_ms``, ``solver_ms`` and ``step_start``, the
world's ``waiting`` events (a lockstep tick whose commands took longer than ``run.cmd_timeout``
of wall time to come), the channels derived for Foxglove (``foxglove/*``: a follower's status
there carries its solve time), and MCAP's ``publish_time``.  :func:`run_channels` gives every other
channel as its sequence of (log time, payload); :func:`differences` says, a line per channel,
where two recordings part.  Across channels too, a lockstep run's file reads the same on both
engines in order of log time (as Foxglove and mcap's readers read it): :func:`in_log_order`.
"""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader

from platoon.io.messages import decode, encode
from platoon.io.recording import Recording

__all__ = [
    "MACHINE_CHANNELS",
    "MACHINE_EVENTS",
    "MACHINE_FIELDS",
    "differences",
    "in_log_order",
    "run_channels",
]

#: Channels (after ``platoon/<run>/``) that are machine time through and through.
MACHINE_CHANNELS = ("timing/world",)
#: Per kind of channel, the fields that are machine time (the rest of the message is compared).
MACHINE_FIELDS = {"node": ("command",), "mpc": ("solve_ms", "solver_ms", "step_start")}
#: Kinds of ``world/events`` that are machine time (left out of the comparison).
MACHINE_EVENTS = ("waiting",)


def run_channels(rec: Recording) -> dict[str, list[tuple[int, bytes]]]:
    """Every channel of the run but machine time: ``key after platoon/<run>/ -> [(log_ns, payload)]``."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    for topic in rec.messages:
        parts = topic.split("/", 2)
        if parts[0] != "platoon" or len(parts) < 3 or parts[2] in MACHINE_CHANNELS:
            continue  # foxglove/* and anything not of the run
        strip = MACHINE_FIELDS.get(parts[2].split("/", 1)[0], ())
        kept = rec.messages.raw(topic)
        if parts[2] == "world/events":
            kept = [(lt, data) for lt, data in kept if not _machine_event(data)]
        out[parts[2]] = [(lt, _without(data, strip)) for lt, data in kept]
    return out


def in_log_order(path: Path) -> list[tuple[str, int, bytes]]:
    """The run's messages as a reader going by log time meets them (mcap's ``log_time_order``).

    ``(key after platoon/<run>/, log_ns, payload)``, with what :func:`run_channels` leaves out
    left out here.
    """
    out = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            parts = channel.topic.split("/", 2)
            if parts[0] != "platoon" or len(parts) < 3 or parts[2] in MACHINE_CHANNELS:
                continue
            if parts[2] == "world/events" and _machine_event(message.data):
                continue
            strip = MACHINE_FIELDS.get(parts[2].split("/", 1)[0], ())
            out.append((parts[2], message.log_time, _without(message.data, strip)))
    return out


def _machine_event(payload: bytes) -> bool:
    try:
        msg = decode(payload)
    except ValueError:
        return False
    return isinstance(msg, dict) and msg.get("kind") in MACHINE_EVENTS


def _without(payload: bytes, fields: tuple[str, ...]) -> bytes:
    if not fields:
        return payload
    try:
        msg = decode(payload)
    except ValueError:
        return payload
    return encode({k: v for k, v in msg.items() if k not in fields})


def differences(a: Recording, b: Recording) -> list[str]:
    """One line per channel on which ``a`` and ``b`` differ (empty: the same run, byte for byte)."""
    ca, cb = run_channels(a), run_channels(b)
    out = []
    for key in sorted(set(ca) | set(cb)):
        x, y = ca.get(key, []), cb.get(key, [])
        if x == y:
            continue
        i = next((i for i, (p, q) in enumerate(zip(x, y)) if p != q), min(len(x), len(y)))
        first = x[i] if i < len(x) else None
        other = y[i] if i < len(y) else None
        out.append(f"{key}: {len(x)} and {len(y)} messages, the first to differ is #{i}: {first} / {other}")
    return out
