"""The platoon benchmark's own instruments: the stall probe and the misses it explains."""

import os
import signal
import time

import pytest

from platoon.studies.bench_platoon import StallProbe, missed_in_stalls


@pytest.mark.slow
def test_the_stall_probe_sees_the_machine_stop():
    # Stopping the probe's process is what a paused VM looks like from inside it.
    with StallProbe() as probe:
        time.sleep(0.3)  # started and sleeping in 2 ms steps
        os.kill(probe.pid, signal.SIGSTOP)
        time.sleep(0.08)
        os.kill(probe.pid, signal.SIGCONT)
        time.sleep(0.1)
    assert any(0.07 <= over < 0.5 for _, over in probe.stalls), probe.stalls
    assert probe._proc.returncode is not None  # reaped


class _Rec:
    def __init__(self, timing):
        self._timing = timing

    def topic(self, name):
        assert name == "timing/world"
        return self._timing


def test_missed_ticks_are_matched_to_the_stalls_they_fall_in():
    everyone = {"leader": 0.0, "f1": 0.0}
    timing = [
        {"sent": 10.0, "arrivals": everyone},  # on time
        {"sent": 10.11, "arrivals": {"leader": 0.0}},  # missed, a stall inside its window
        {"sent": 10.22, "arrivals": {}},  # missed, the stall ended before it
        {"sent": 10.33, "arrivals": {"f1": 0.0}},
    ]  # missed, a stall starts after its window
    stalls = [(10.12, 0.05), (10.30, 0.09), (10.40, 0.02)]
    # Windows of 0.055 s: tick 1 [10.11, 10.165] holds the first stall; tick 2 [10.22, 10.275]
    # none (the first ended at 10.172, the second starts at 10.30); tick 3 [10.33, 10.385] the
    # second (10.30 to 10.392).
    assert missed_in_stalls(_Rec(timing), stalls, robots=2, window=0.055) == (3, 2)
    assert missed_in_stalls(_Rec(timing), [], robots=2, window=0.055) == (3, 0)


@pytest.mark.slow
def test_the_messages_a_tick_of_three_followers_costs(tmp_path):
    """Counted, so that a change that sends more (or fewer) messages is seen and its commit says why.

    K = 3, 20 lockstep ticks: the world's poses of every robot 4 times a tick (its substeps) and
    once at the start, in one message each (recorded per robot); the camera's frames of a tick in
    one message; per robot one command; per follower one diagnostics; the clock and camera/ready
    each tick and once more at the end (the final tick), the timing each tick, one done.
    """
    from collections import Counter

    from platoon.config import load_config
    from platoon.io.recording import read_recording
    from platoon.runtime.launcher import launch
    from platoon.studies.bench_platoon import messages_per_tick

    over = ["platoon.followers=3", "sim.duration=2.2"]
    res = launch(load_config(None, over), None, over, record=tmp_path / "m.mcap")
    assert res.ok and res.ticks == 20  # the launcher counts every tick, the last one too
    rec = read_recording(res.recording)
    assert sum(1 for m in rec.topic("clock") if not m.get("final")) == 20
    per_key = Counter()
    for topic, msgs in rec.messages.items():
        if topic.startswith(f"platoon/{rec.run}/"):
            key = topic.split("/", 2)[2]
            for robot in ("leader", "f1", "f2", "f3"):
                key = key.replace(f"/{robot}/", "/<robot>/").removesuffix(f"/{robot}")
            per_key[key] += len(msgs)
    frames = len(rec.topic("camera/f1/pose"))
    assert all(len(rec.topic(f"camera/{r}/pose")) == frames for r in ("leader", "f2", "f3"))
    assert 0 < frames <= round(2.2 * 30) + 1
    assert per_key == {
        "world/<robot>/pose": 4 * (4 * 20 + 1),
        "camera/<robot>/pose": 4 * frames,
        "cmd": 4 * 20,
        "mpc/<robot>/diagnostics": 3 * 20,
        "clock": 21,
        "camera/ready": 21,
        "timing/world": 20,
        "world/done": 1,
        # provenance: every node once, before its first message (the recorder writes its own);
        # the leader's ``node/leader`` is normalised like the robots' keys above
        "node": 1,
        **{f"node/{n}": 1 for n in ("world", "camera", "controller-f1", "controller-f2", "controller-f3")},
    }, per_key
    # The camera's ready of the last tick; the world's final one carries no count, and the two
    # come from different nodes, so the recorder may hold them in either order.
    last = max((m for m in rec.topic("camera/ready") if not m.get("final")), key=lambda m: m["tick"])
    batches = last["batches"]
    # 20 ticks, frames delivered from the camera's latency on (its first tick or two: none).
    assert 18 <= batches <= 20
    wire = sum(per_key.values()) - per_key["world/<robot>/pose"] - per_key["camera/<robot>/pose"]
    assert messages_per_tick(rec) == (wire + (4 * 20 + 1) + batches) / 20
