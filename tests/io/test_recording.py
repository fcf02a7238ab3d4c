"""The recorder's order: one instant's messages, however they came, written in the graph's order."""

from __future__ import annotations

import random

from agents.recorder import order_hold
from platoon.analysis.identity import in_log_order
from platoon.config import load_config
from platoon.io.graph import run_graph
from platoon.io.messages import Keys, encode
from platoon.io.recording import Recorder, read_recording

K = Keys("order")


def _ticks(cfg, n: int) -> list[list[tuple[str, dict]]]:
    """``n`` ticks of messages, each tick's in the order the one-process engine puts them."""
    out = []
    for i in range(n):
        t = round(i * cfg.mpc.Ts, 9)
        tick = [(K.clock, {"t": t, "tick": i}), (K.camera_ready, {"t": t, "tick": i})]
        tick += [(K.cmd("leader"), {"t": t, "omega_l": 1.0, "omega_r": 1.0})]
        for robot in ("f1", "f2"):
            tick += [(K.cmd(robot), {"t": t, "omega_l": 0.5, "omega_r": 0.5, "robot": robot})]
            tick += [(K.diagnostics(robot), {"t": t, "status": "optimal", "robot": robot})]
        out.append(tick)
    return out


def _write(path, messages, **order) -> None:
    rec = Recorder(path, {"config": {"toml_json": "{}", "run": K.run}}, **order)
    for key, msg in messages:
        rec.write(key, encode(msg), msg)
    rec.finish()


def test_messages_of_an_instant_are_written_in_one_order_however_they_came(tmp_path):
    cfg = load_config(None, ["platoon.followers=2"])
    order = run_graph(cfg, K).instant_order()
    ticks = _ticks(cfg, 12)
    came = []
    rng = random.Random(7)
    late: list[tuple[str, dict]] = []
    for tick in ticks:
        shuffled = list(tick)
        rng.shuffle(shuffled)
        # A diagnostics message overtaken by the next tick (the world does not wait for it).
        slow = [m for m in shuffled if m[0] == K.diagnostics("f2")]
        came += late + [m for m in shuffled if m not in slow]
        late = slow
    came += late
    in_order = [m for tick in ticks for m in tick]
    kw = {"order": order, "hold": order_hold(cfg)}
    _write(tmp_path / "a.mcap", in_order, **kw)
    _write(tmp_path / "b.mcap", came, **kw)
    _write(tmp_path / "c.mcap", came)  # no order: as they came
    a, b, c = (in_log_order(tmp_path / f"{x}.mcap") for x in "abc")
    assert a == b and len(a) == len(in_order)
    assert c != a and sorted(c) == sorted(a)  # the same messages, in the order they came
    # Within an instant the world's keys first, then the leader's, then each follower's.
    first = [key for key, at, _ in a if at == 0]
    assert first == ["clock", "camera/ready", "cmd/leader", "cmd/f1", "mpc/f1/diagnostics", "cmd/f2",
                     "mpc/f2/diagnostics"]  # fmt: skip
    # Per channel nothing moved: the run's recording reads as before.
    ra, rc = read_recording(tmp_path / "a.mcap"), read_recording(tmp_path / "c.mcap")
    assert {k: ra.messages.raw(k) for k in ra.messages} == {k: rc.messages.raw(k) for k in rc.messages}


def test_a_message_later_than_the_hold_is_written_still(tmp_path):
    cfg = load_config(None, ["platoon.followers=2"])
    ticks = _ticks(cfg, 10)
    stray = (K.diagnostics("f1"), {"t": 0.0, "status": "optimal", "robot": "f1", "late": True})
    came = [m for tick in ticks for m in tick]
    came.insert(len(came) - 3, stray)  # nine ticks late: past every hold
    _write(tmp_path / "late.mcap", came, order=run_graph(cfg, K).instant_order(), hold=order_hold(cfg))
    rec = read_recording(tmp_path / "late.mcap")
    diagnostics = rec.messages[K.diagnostics("f1")]
    assert len(diagnostics) == 11 and [lt for lt, m, _ in diagnostics if m.get("late")] == [0]
    assert sum(len(v) for v in rec.messages.values()) == len(came)
