"""Learn a follower: a linear policy for the last of three, by the cross-entropy method (numpy only).

    PYTHONPATH=. python examples/learn_follower.py --out follower.npz
    platoon run --set platoon.followers=3 --set robots.f3.controller.kind=policy \
        --set robots.f3.controller.policy=follower.npz

The learner is f3 of the paper's scenario (``platoon.envs.FollowerEnv``: the real run on the
one-process engine, f1 and f2 the hybrid MPC); its policy maps the env's observation vector to
the wheel speeds through a linear map, ``omega = W f + b``.  Each generation draws ``--population``
parameter vectors around the mean, scores each by its episode's return (the env's reward), and
moves the mean to the ``--elite`` best.  The search starts from the mean of a prior: a point of
the right sign on the two entries that matter (speed by the gap error, turn by the predecessor's
side), so a generation's episodes are runs worth scoring.  Then it evaluates the learned policy,
``pure_pursuit`` and the hybrid MPC on held-out seeds and prints their return, min gap and common
spacing RMS side by side, and writes the learning curve (``--curve``, a PNG).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import platoon.envs  # noqa: F401 - registers the env
from agents.local import LocalEngine
from platoon.analysis.metrics import summary
from platoon.config import load_config
from platoon.control.features import FEATURES
from platoon.control.policy import save_policy
from platoon.control.registry import build
from platoon.envs import FollowerEnv

OVER = ["platoon.followers=3"]
N = len(FEATURES)


def unpack(theta: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The policy's one layer from the flat parameters (2 N weights, 2 biases)."""
    return [(theta[: 2 * N].reshape(2, N), theta[2 * N :])]


def episode(env: FollowerEnv, theta: np.ndarray, seed: int) -> float:
    """The return of one episode of the linear policy ``theta``."""
    ((W, b),) = unpack(theta)
    vec, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        vec, reward, terminated, truncated, _ = env.step(W @ vec + b)
        total += reward
        done = terminated or truncated
    return total


def prior(r: float, l: float) -> tuple[np.ndarray, np.ndarray]:
    """The search's first mean and spread: speed by the gap error, turn towards the predecessor."""
    mean, std = np.zeros(2 * N + 2), np.full(2 * N + 2, 0.5)
    gap, side = FEATURES.index("gap_error"), FEATURES.index("pred_y")
    mean[gap], mean[N + gap] = 1.0 / r, 1.0 / r
    mean[side], mean[N + side] = -l / r, l / r
    std[[gap, N + gap]], std[[side, N + side]] = 0.5 / r, 0.5 * l / r
    return mean, std


def train(env: FollowerEnv, generations: int, population: int, elite: int, seeds: list[int]) -> tuple:
    """Cross-entropy method: (the best mean, the curve of each generation's mean return)."""
    rng = np.random.default_rng(0)
    mean, std = prior(env.params.r, env.params.l)
    curve = []
    for g in range(generations):
        thetas = mean + std * rng.standard_normal((population, mean.size))
        scores = np.array([np.mean([episode(env, th, s) for s in seeds]) for th in thetas])
        best = thetas[np.argsort(scores)[-elite:]]
        mean, std = best.mean(axis=0), best.std(axis=0) + 1e-3
        curve.append(float(np.mean([episode(env, mean, s) for s in seeds])))
        print(f"generation {g + 1}/{generations}: mean return {curve[-1]:.2f}, best drawn {scores.max():.2f}")
    return mean, curve


def evaluate(kind: str, policy: Path | None, seeds: list[int], duration: float) -> dict:
    """Return, min gap and common spacing RMS of f3 under ``kind`` over ``seeds`` (the real run)."""
    out = {"return": [], "min_gap": [], "spacing_rms": [], "collisions": 0}
    for s in seeds:
        over = [*OVER, f"sim.duration={duration}", f"sim.seed={s}"]
        mine = [f"robots.f3.controller.kind={kind}"] + (
            [f"robots.f3.controller.policy={policy}"] if policy else []
        )
        # Its return in the env: the env driven by that controller's own decisions (the same run).
        ctrl = build(load_config(None, [*over, *mine]), "f3")
        env = FollowerEnv(load_config(None, over))
        vec, info = env.reset(seed=s)
        total, done = 0.0, False
        while not done:
            vec, reward, terminated, truncated, info = env.step(
                np.array(ctrl.decide(info["observation"]).omega)
            )
            total += reward
            done = terminated or truncated
        out["return"].append(total)
        res = LocalEngine(load_config(None, [*over, *mine]), record=False).run()
        m = summary(res.kept)["followers"]["f3"]
        out["min_gap"].append(m["min_gap_m"])
        out["spacing_rms"].append(m["common_spacing_error_rms_m"])
        out["collisions"] += int(res.done.get("collisions", 0))
    return out


def main(argv: list[str] | None = None) -> int:
    """Train, write the policy file, evaluate it beside pure pursuit and the hybrid MPC."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("follower.npz"), help="the policy file to write")
    ap.add_argument("--generations", type=int, default=12)
    ap.add_argument("--population", type=int, default=12)
    ap.add_argument("--elite", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0, help="sim seconds of a training episode")
    ap.add_argument("--train-seeds", default="0,1")
    ap.add_argument("--test-seeds", default="100,101,102,103,104")
    ap.add_argument("--curve", type=Path, default=None, help="write the learning curve here (PNG)")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    env = FollowerEnv(load_config(None, [*OVER, f"sim.duration={args.duration}"]))
    seeds = [int(s) for s in args.train_seeds.split(",")]
    mean, curve = train(env, args.generations, args.population, args.elite, seeds)
    save_policy(args.out, unpack(mean))
    print(f"trained in {time.monotonic() - t0:.0f} s: {args.out}")
    if args.curve is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(range(1, len(curve) + 1), curve, marker="o")
        ax.set_xlabel("generation")
        ax.set_ylabel("mean return (training seeds)")
        ax.set_title("cross-entropy method, linear policy for f3 of three")
        fig.tight_layout()
        fig.savefig(args.curve, dpi=110)
    test = [int(s) for s in args.test_seeds.split(",")]
    print(f"held-out seeds {test}, {args.duration:g} s: f3's return, min gap [m], common spacing RMS [m]")
    for kind, policy in (("policy", args.out.resolve()), ("pure_pursuit", None), ("hybrid_mpc", None)):
        e = evaluate(kind, policy, test, args.duration)
        ret = f"{np.mean(e['return']):8.2f}"
        print(f"  {kind:12s} return {ret}  min gap {min(e['min_gap']):.4f}  "
              f"spacing RMS {np.mean(e['spacing_rms']):.4f}  collisions {e['collisions']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
