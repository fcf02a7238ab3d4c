"""Camera node: ground truth in, observed poses out, each delivered ``latency`` after capture.

Per clock tick it waits until it holds every robot's ground truth up to the tick's time, makes
the frames captured since the last tick, publishes those due by now (in one ``camera/poses``
message), then ``camera/ready`` with the capture time of the newest frame of each robot it has
delivered, the frames sent per robot and the ``camera/poses`` messages sent so far.
"""

from __future__ import annotations

import heapq

from agents.common import NodeContext
from platoon.config import Config
from platoon.io.messages import MAX_PAYLOAD, Keys, encode, encode_frame, parse, poses, poses_payload
from platoon.io.transport import Bus, Sample
from platoon.io.wire import in_sequence
from platoon.problem.chain import robot_names
from platoon.sim.camera import CameraModel, interpolate


def run(cfg: Config, bus: Bus, keys: Keys) -> int:
    """Make and deliver the frames of every tick until the run ends; returns 0."""
    names = robot_names(cfg.platoon.followers)
    cam = CameraModel.from_config(cfg)
    # Python floats, not numpy arrays: the same arithmetic, bit for bit, at a fraction of its cost.
    history: dict[str, list[tuple[float, tuple[float, float, float]]]] = {n: [] for n in names}
    # (delivery t, order, robot, capture t, payload)
    pending: list[tuple[float, int, str, float, bytes]] = []
    delivered: dict[str, float] = {}
    sent: dict[str, int] = {}  # frames published per robot, so a reader knows when it has all
    batches = 0  # camera/poses messages published
    order = 0
    dropped = 0
    truth = bus.subscribe(keys.world_poses)
    clock = bus.subscribe(keys.clock)
    bus.declare_publisher(keys.camera_poses)
    put_ready = bus.serve_latest(keys.camera_ready)
    bus.ready()

    def take(sample: Sample) -> None:
        nonlocal dropped
        batch = poses(sample[1])
        if batch is None:  # unreadable
            dropped += 1
            return
        for robot, msg in batch:
            hist = history.get(robot) if msg is not None else None
            if msg is None or hist is None:
                dropped += 1
            elif not hist or msg["t"] > hist[-1][0]:
                hist.append((msg["t"], (float(msg["x"]), float(msg["y"]), float(msg["theta"]))))
                if len(hist) > 256:
                    del hist[:128]

    expected = 0
    while True:
        tick = parse(clock.recv()[1], "clock")
        if tick is None or not in_sequence(tick, expected, cfg.mpc.Ts):
            dropped += 1
            continue
        expected += 1
        if tick.get("final"):
            return 0
        t = tick["t"]
        # Ground truth up to t for every robot (poses precede the clock on the same link,
        # but they sit in another channel: wait until they are all in).
        while True:
            while (s := truth.try_recv()) is not None:
                take(s)
            if all(h and h[-1][0] >= t - 1e-9 for h in history.values()):
                break
            take(truth.recv())
        for k in cam.frames_until(t):
            tf = cam.frame_time(k)
            for n in names:
                hist = history[n]
                i = len(hist) - 1  # the newest pose at or before the frame's instant
                while hist[i][0] > tf + 1e-9:
                    i -= 1  # (the history reaches back past every frame not yet taken)
                t0, p0 = hist[i]
                t1, p1 = hist[min(i + 1, len(hist) - 1)]
                obs = cam.observe(n, tf, interpolate(tf, t0, p0, t1, p1))
                if obs is not None:
                    delay = obs.pop("delay")
                    payload = encode_frame(obs)  # a broken camera's NaN goes out as NaN
                    heapq.heappush(pending, (tf + delay, order, n, tf, payload))
                    order += 1
        out = []
        while pending and pending[0][0] <= t + 1e-9:
            _, _, n, captured, payload = heapq.heappop(pending)
            out.append(payload)
            delivered[n] = max(delivered.get(n, -1.0), round(captured, 9))
            sent[n] = sent.get(n, 0) + 1
        for batch in fitted(t, out):  # one message a tick, or more where one cannot hold them
            bus.put(keys.camera_poses, batch)
            batches += 1
        ready = {"t": t, "tick": tick["tick"], "frames": delivered, "sent": sent, "dropped": dropped}
        put_ready(encode({**ready, "batches": batches}))


def fitted(t: float, frames: list[bytes]) -> list[bytes]:
    """``camera/poses`` messages of ``frames`` at ``t``, each within :data:`MAX_PAYLOAD` (none if no frame).

    A high ``camera.fps`` for a long chain (or a spike's held-back frames) can make one tick's
    frames more than a message may hold: they go in halves, as many as it takes (the ready's
    ``batches`` counts them all, so readers wait for every one).
    """
    if not frames:
        return []
    payload = poses_payload(t, frames)
    if len(payload) <= MAX_PAYLOAD or len(frames) == 1:
        return [payload]
    half = len(frames) // 2
    return fitted(t, frames[:half]) + fitted(t, frames[half:])


def main(ctx: NodeContext) -> int:
    """The camera process: :func:`run` on Zenoh."""
    with ctx.bus("camera") as bus:
        return run(ctx.cfg, bus, ctx.keys)
