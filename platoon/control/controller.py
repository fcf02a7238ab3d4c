"""A follower's controller: observations in, wheel command out (pure; no bus, no clock).

It moves to the paper's moving frame (Eq. 3), predicts its predecessor, solves the hybrid MPC
and maps the result back.  Delay compensation (docs/design.md): an observation of itself taken
``latency`` seconds ago is rolled forward by the commands it sent since then.

Three additions to the paper's loop keep a braking chain apart (README, "Faults and shutdown";
each is off in a ``FollowerController()`` built with no arguments, which is the paper's loop, and
on in every shipped run config but the ``paper_fig*`` ones):

* an own-pose observer: the rolled-forward frame is blended with the pose dead-reckoned from
  the previous estimate by the command sent, so one frame's pixel and noise error moves the
  estimate by only a fraction (``own_filter``);
* backing off only for safety: when the optimum drives backwards while standing still would
  meet Eq. 13, the follower stands (and still turns) instead.  Backing up to win back the ε
  margin moves a robot towards its own follower, whose view of it is old, and the waves that
  start that way grow down a chain.
* and then only as far as safety demands (``back_off="minimal"``): when Eq. 13
  does demand backing, the follower backs at the least speed that puts it back on the d_safe
  boundary in one step, not at the optimum's speed, which aims for d_safe + ε and so pushes
  the next follower, parked at its own d_safe boundary, ε further in (what it gains on the
  paper scenario: docs/benchmarks.md, "Design choices, measured").
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from platoon.config import Config
from platoon.control.cooperative import PlanUse, leave_point, widen
from platoon.control.mpc import HybridMPC, Solution
from platoon.control.observation import smooth_frames
from platoon.control.protocol import Decision, Observation
from platoon.problem.guards import guard_rows
from platoon.problem.model import exact_pose
from platoon.problem.obstacles import Obstacle
from platoon.problem.params import AVOID, BACK_OFF, PREDICTIONS, REFERENCES, MPCParams, one_of
from platoon.problem.tracking import plan_reference
from platoon.problem.trail import Trail

__all__ = [
    "to_moving_frame",
    "to_world_frame",
    "world_rows",
    "predict_leader",
    "roll",
    "FollowerController",
    "HybridMPCPolicy",
    "Step",
    "from_config",
]


def to_moving_frame(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points (n, 2) in the frame of ``pose`` = (x, y, theta) (Eq. 3)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    # Scalar arithmetic: a horizon has one or two points, where numpy's overhead dominates.
    return np.array(
        [
            (c * (px - x) + s * (py - y), -s * (px - x) + c * (py - y))
            for px, py in np.asarray(points, dtype=float).reshape(-1, 2).tolist()
        ]
    ).reshape(-1, 2)


def clip_wheels(omega: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``np.clip(omega, lo, hi)`` of a command's wheel speeds, NaN kept (a fifth of its cost)."""
    return np.array([lo if w < lo else hi if w > hi else w for w in np.asarray(omega, dtype=float).tolist()])


def to_world_frame(pose: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Moving-frame poses ``local`` = (x, y, theta, ...) of ``pose``'s frame, in world coordinates.

    One pose (3,) for a row, (n, 3) for n rows (the frame's cosine and sine taken once).
    """
    rows = np.asarray(local, dtype=float)
    out = np.array(world_rows(pose, rows.reshape(-1, rows.shape[-1]).tolist()))
    return out[0] if rows.ndim == 1 else out


def world_rows(pose: Sequence[float] | np.ndarray, rows: list[list[float]]) -> list[list[float]]:
    """:func:`to_world_frame` of rows (x, y, theta, ...) as lists, in and out (what a message holds)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    return [[x + c * lx - s * ly, y + s * lx + c * ly, th + lth] for lx, ly, lth, *_ in rows]


def roll(
    pose: np.ndarray, since: float, now: float, sent: Sequence[tuple[float, Any]], r: float, l: float
) -> np.ndarray:
    """``pose`` at ``since`` [s] moved to ``now`` [s] by the commands ``sent`` (Eq. 4, exactly).

    ``sent`` is (start time [s], (omega_L, omega_R) [rad/s]) in time order; each holds until the
    next one starts, the last until ``now``.
    """
    if now <= since:
        return pose
    t = since
    # Commands are in time order: skip those that ended before the observation.
    first = len(sent) - 1
    while first > 0 and sent[first][0] > since:
        first -= 1
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])  # on Python floats: exact_step's arithmetic
    moved = False
    for i in range(max(first, 0), len(sent)):
        start, cmd = sent[i]
        end = sent[i + 1][0] if i + 1 < len(sent) else now
        a, b = max(start, t), min(end, now)
        if b > a:
            x, y, th = exact_pose(x, y, th, float(cmd[0]), float(cmd[1]), b - a, r, l)
            moved, t = True, b
    return np.array([x, y, th]) if moved else pose


def predict_leader(
    mode: str, horizon: int, Ts: float, last: np.ndarray, velocity: np.ndarray | None, ahead: float = 0.0
) -> np.ndarray:
    """Predicted leader positions (N, 2) for t+1..t+N.

    Parameters
    ----------
    mode : {"hold", "constant_velocity"}
    last : array (2,)
        Last observed leader position [m].
    velocity : array (2,) or None
        Estimated leader velocity [m/s] (constant-velocity mode; None acts as hold).
    ahead : float
        Age of ``last`` [s] at the current instant (its latency), added to the extrapolation.
    """
    last = np.asarray(last, dtype=float)
    if mode == "hold" or velocity is None:
        # (the rows built from a list: np.tile costs four times as much at this size)
        return np.array([last.tolist()] * horizon) if last.ndim == 1 else np.tile(last, (horizon, 1))
    if mode != "constant_velocity":
        raise ValueError(f"unknown prediction {mode!r}; expected {one_of(PREDICTIONS)}")
    k = np.arange(1, horizon + 1)[:, None]
    return last + np.asarray(velocity, dtype=float) * (k * Ts + ahead)


@dataclass(frozen=True)
class Step:
    """One control decision: the command, the solution, and the inputs it was made from."""

    omega: np.ndarray
    solution: Solution
    own_pose: np.ndarray
    leader_world: np.ndarray
    #: the optimum drove backwards and the command does less: stands (and turns) where standing
    #: is safe, or, with ``back_off="minimal"``, backs only as fast as Eq. 13 demands
    held_back: bool = False

    def world_poses(self) -> tuple[list[float], list[list[float]]]:
        """The first reference and the predicted poses over the horizon, world frame, as lists.

        (x [m], y [m], theta [rad]) each, in one pass: what a decision's diagnostics and plan hold.
        """
        sol = self.solution
        first = np.asarray(sol.reference, dtype=float)[0].tolist()
        states = np.asarray(sol.states, dtype=float)[1:].tolist()
        reference, *planned = world_rows(self.own_pose, [first, *states])
        return reference, planned

    def predicted_world(self) -> np.ndarray:
        """The predicted positions (x, y) [m] over the horizon, (N, 2), in the world frame."""
        return self.predicted_poses()[:, :2]

    def predicted_poses(self) -> np.ndarray:
        """The predicted poses (x, y [m], theta [rad]) over the horizon, (N, 3), world frame: its plan."""
        return np.array(self.world_poses()[1])

    @property
    def reference_world(self) -> np.ndarray:
        """The first reference q_e(1|t) = (x [m], y [m], theta [rad]) in the world frame."""
        return np.array(self.world_poses()[0])


class FollowerController:
    """Hybrid-MPC follower: ``step(own, lead)`` returns the wheel command to apply now.

    Parameters
    ----------
    params : MPCParams
    prediction : {"hold", "constant_velocity"}
        How the predecessor's future positions are predicted.
    delay_compensation : bool
        Roll the own observed pose forward over its age by the commands already sent.
    backend : str
        HybridMPC backend.
    own_filter : float
        Observer gain in (0, 1]: the share of each new frame in the own-pose estimate; 1 (the
        default here) takes every frame as it is (the paper's loop).
    back_off : {"minimal", "safety", "always"}
        "minimal": drive backwards only when Eq. 13 demands it, at the least speed that meets
        it; "safety": only when Eq. 13 demands it, at the optimum's speed (see the module
        docstring); "always" (the default here; runs take ``mpc.back_off``, "minimal" unless a
        config says otherwise): apply the optimum as it is.
    time_budget : float
        Seconds each solve may take (0, the default: no limit); see :class:`HybridMPC`.
    reference : {"direct", "trail"}
        "direct" (the paper's): the reference is d_des straight behind the predecessor; "trail":
        d_des of arc behind it along the positions it was seen at (:class:`Trail`), "direct"
        while that trail is shorter.
    avoid : {"predecessor", "all"}
        "predecessor" (the paper's Eq. 13); "all": also every other robot in ``step``'s
        ``others`` and every one of ``obstacles`` within reach (:mod:`platoon.problem.guards`).
    obstacles : sequence of Obstacle
        The floor plan's static obstacles (``world.obstacles``).
    body : float
        The robot's collision radius [m] (``world.robot_radius``), kept off the obstacles.
    """

    def __init__(
        self,
        params: MPCParams | None = None,
        *,
        prediction: str = "hold",
        delay_compensation: bool = True,
        backend: str = "enumeration",
        own_filter: float = 1.0,
        back_off: str = "always",
        time_budget: float = 0.0,
        reference: str = "direct",
        avoid: str = "predecessor",
        obstacles: Sequence[Obstacle] = (),
        body: float = 0.035,
    ) -> None:
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be {one_of(PREDICTIONS)}, got {prediction!r}")
        if not 0.0 < own_filter <= 1.0:
            raise ValueError(f"own_filter must be in (0, 1], got {own_filter!r}")
        if back_off not in BACK_OFF:
            raise ValueError(f"back_off must be {one_of(BACK_OFF)}, got {back_off!r}")
        if reference not in REFERENCES:
            raise ValueError(f"reference must be {one_of(REFERENCES)}, got {reference!r}")
        if avoid not in AVOID:
            raise ValueError(f"avoid must be {one_of(AVOID)}, got {avoid!r}")
        self.avoid, self.obstacles, self.body = avoid, tuple(obstacles), float(body)
        self.own_filter = float(own_filter)
        self.back_off = back_off
        self.params = params or MPCParams()
        self.prediction = prediction
        self.delay_compensation = delay_compensation
        self.mpc = HybridMPC(self.params, backend=backend, time_budget=time_budget)
        self.omega_prev = np.zeros(2)
        # (start time, command) of commands sent, for delay compensation.
        self._sent: deque[tuple[float, tuple[float, ...]]] = deque(maxlen=64)
        self._lead_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=2)
        # The predecessor's trail, twice the longest desired distance (at full speed) of it.
        fastest = np.full(2, self.params.omega_max)
        self.trail = Trail(2 * self.params.desired_distance(fastest)) if reference == "trail" else None
        # (time, own pose estimate, capture time of the frame last blended in)
        self._estimate: tuple[float, np.ndarray, float] | None = None

    def reset(self) -> None:
        """Forget commands, leader history, the own-pose estimate and warm starts."""
        self.omega_prev = np.zeros(2)
        self._sent.clear()
        self._estimate = None
        self.forget_predecessor()
        self.mpc.reset()

    def forget_predecessor(self) -> None:
        """Forget the predecessor's history (its velocity, its trail): it is another robot now."""
        self._lead_hist.clear()
        if self.trail is not None:
            self.trail.clear()

    def compensate(self, own: np.ndarray, own_t: float, now: float) -> np.ndarray:
        """Own pose at ``now`` from an observation at ``own_t``, by the commands sent since."""
        pose = np.asarray(own, dtype=float)[:3].copy()
        if not self.delay_compensation:
            return pose
        return self._roll(pose, own_t, now)

    def _roll(self, pose: np.ndarray, own_t: float, now: float) -> np.ndarray:
        """``pose`` at ``own_t`` moved to ``now`` by the commands sent in between (Eq. 4)."""
        return roll(pose, own_t, now, list(self._sent), self.params.r, self.params.l)

    def warm_up(self) -> None:
        """Solve a few representative steps, then forget them (:meth:`HybridMPC.reset`).

        What the first solves would load or build lazily (modules, the solver's mode-family
        cache) is in place before the first tick; warm starts are forgotten again, so the
        decisions are those of a fresh controller and a run replays exactly.
        """
        p = self.params
        for k in range(p.modes):
            th = 2 * math.pi * k / p.modes
            for dist in (0.3, 0.16, 0.14):
                lead = np.array([[dist * math.cos(th), dist * math.sin(th)]] * p.horizon)
                self.mpc.solve(np.zeros(5), lead)
        self.mpc.reset()

    def record_command(self, now: float, omega: np.ndarray) -> None:
        """Note that ``omega`` [rad/s] is applied from ``now`` [s] on.

        :meth:`step` and :meth:`brake` do this themselves; call it for a command decided
        elsewhere, so that delay compensation rolls the own pose forward by it.
        """
        self.omega_prev = np.array(omega, dtype=float)
        self._sent.append((now, tuple(self.omega_prev.tolist())))

    def brake(self, now: float) -> np.ndarray:
        """Record a standstill command sent at ``now`` [s] without solving (stale view, no frames)."""
        self.record_command(now, np.zeros(2))
        return self.omega_prev.copy()

    def estimate(self, own: np.ndarray, own_t: float, now: float) -> np.ndarray:
        """Own pose at ``now``: the compensated frame blended with the dead-reckoned estimate."""
        z = self.compensate(own, own_t, now)
        est = self._estimate
        if self.own_filter < 1.0 and est is not None and now >= est[0]:
            t_est, pose_est, frame_t = est
            prior = self._roll(pose_est.copy(), t_est, now)  # dead reckoning by the commands sent
            if own_t <= frame_t:
                z = prior  # no new frame: dead reckoning alone
            else:
                # On Python floats: numpy's elementwise arithmetic, without its overhead at size 3.
                (zx, zy, zth), (px, py, pth) = z.tolist(), prior.tolist()
                dth = (zth - pth + math.pi) % (2 * math.pi) - math.pi
                a = self.own_filter
                z = np.array([px + a * (zx - px), py + a * (zy - py), pth + a * dth])
        self._estimate = (now, z.copy(), own_t)
        return z

    def step(
        self,
        own: np.ndarray,
        lead: np.ndarray,
        *,
        now: float = 0.0,
        own_t: float | None = None,
        lead_t: float | None = None,
        others: Sequence[tuple[float, float]] = (),
        lead_plan: np.ndarray | None = None,
        extra_gap: float = 0.0,
    ) -> Step:
        """Decide the command for the instant ``now`` [s].

        Parameters
        ----------
        own : array (3,)
            Observed own pose (x, y, theta), captured at ``own_t`` (default ``now``).
        lead : array (2,) or (3,)
            Observed predecessor position, captured at ``lead_t`` (default ``now``).
        others : sequence of (x, y)
            With ``avoid = "all"``: the other robots' positions [m] it guards against, held.
        lead_plan : array (N, 2), optional
            The predecessor's own plan [m] for ``now + Ts .. now + N Ts`` (issue 27's radio,
            :func:`platoon.problem.radio.align_plan`): the reference is taken behind it instead
            of behind ``mpc.prediction``'s; Eq. 13 keeps to the observed position, so a wrong
            plan moves the reference only (a trail reference, if any, still comes first).
        extra_gap : float
            [m] more than d_des behind the predecessor's prediction (a gap opened for a joiner,
            issue 27); Eq. 13 is unchanged.
        """
        own_t = now if own_t is None else own_t
        lead_t = now if lead_t is None else lead_t
        p = self.params
        pose = self.estimate(own, own_t, now)
        lead_xy = np.asarray(lead, dtype=float)[:2]
        if not self._lead_hist or lead_t > self._lead_hist[-1][0]:
            self._lead_hist.append((lead_t, lead_xy))
            if self.trail is not None:
                self.trail.push(float(lead_xy[0]), float(lead_xy[1]))
        vel = None
        if len(self._lead_hist) == 2 and self.prediction != "hold":  # (holding, it needs none)
            (t0, p0), (t1, p1) = self._lead_hist
            vel = (p1 - p0) / (t1 - t0)
        lead_world = predict_leader(self.prediction, p.horizon, p.Ts, lead_xy, vel, now - lead_t)
        lead_local = to_moving_frame(pose, lead_world)
        state = np.array([0.0, 0.0, 0.0, *self.omega_prev.tolist()])
        guards = None
        if self.avoid == "all":
            guards = guard_rows(p, pose, others, self.obstacles, self.body)
        target = self._trail_target(pose, lead_xy)
        if target is None and (lead_plan is not None or extra_gap > 0):
            ahead = lead_plan if lead_plan is not None else lead_world
            if extra_gap > 0:  # the points it aims d_des behind, moved extra_gap towards it
                ahead = widen(ahead, pose, extra_gap)
            target = plan_reference(p, state, to_moving_frame(pose, ahead))
        sol = self.mpc.solve(state, lead_local, target, guards)
        omega = clip_wheels(sol.command, p.omega_min, p.omega_max)
        held_back = False
        wl, wr = omega.tolist()
        if self.back_off in ("safety", "minimal") and wl + wr < 0:
            mean = (wl + wr) / 2  # omega.mean(), at a tenth of its cost
            # Standing still meets Eq. 13 at k = 0 when the predicted predecessor is
            # d_safe + margin away (the tightened distance, or robots would park inside it).
            (lx0, ly0), (px, py) = lead_world[0].tolist(), pose[:2].tolist()
            dist = math.hypot(lx0 - px, ly0 - py)
            if dist >= p.safe_distance:
                omega = omega - mean  # keep the turn, drop the backward part
                held_back = True
            elif self.back_off == "minimal":
                lx, ly = lead_local[0].tolist()
                ex = lx / max(dist, 1e-9)
                if ex > 1e-3:
                    # The least backward speed that meets Eq. 13 at k = 0 (the robot moves along
                    # its heading, the x axis of the moving frame): r Ts s ex = dist - d_safe'.
                    need = (dist - p.safe_distance) / (p.r * p.Ts * ex)
                    if need > mean + 1e-9:  # the optimum backs faster than Eq. 13 demands
                        turn = omega - mean
                        omega = clip_wheels(turn + need, p.omega_min, p.omega_max)
                        held_back = True
        self.omega_prev = omega.copy()
        self._sent.append((now, tuple(omega.tolist())))  # (floats: what roll() reads)
        return Step(omega=omega, solution=sol, own_pose=pose, leader_world=lead_world, held_back=held_back)

    def _trail_target(self, pose: np.ndarray, lead_xy: np.ndarray) -> np.ndarray | None:
        """The trail's point d_des behind the predecessor, in the moving frame of ``pose`` (or None)."""
        if self.trail is None:
            return None
        d_des = self.params.desired_distance(self.omega_prev)
        at = self.trail.behind(d_des, (float(lead_xy[0]), float(lead_xy[1])))
        if at is None:
            return None  # a trail shorter than d_des: the direct reference
        xy = to_moving_frame(pose, at[:2])[0]
        return np.array([xy[0], xy[1], at[2] - float(pose[2])])


def from_config(cfg: Config, *, time_budget: float | None = None) -> FollowerController:
    """The follower controller a run's :class:`platoon.config.Config` describes.

    ``time_budget`` [s] overrides the config's (the replay recomputes with none).
    """
    m = cfg.mpc
    return FollowerController(
        cfg.mpc_params(),
        prediction=m.prediction,
        delay_compensation=m.delay_compensation,
        backend=m.backend,
        own_filter=m.own_filter,
        back_off=m.back_off,
        time_budget=cfg.time_budget() if time_budget is None else time_budget,
        reference=cfg.platoon.reference,
        avoid=m.avoid,
        obstacles=cfg.world.obstacles,
        body=cfg.world.robot_radius,
    )


class HybridMPCPolicy:
    """The hybrid MPC as a follower controller of the protocol (``controller.kind = "hybrid_mpc"``).

    Each tick it takes its own newest frame and the mean of its predecessor's frames within
    ``mpc.lead_window`` of the newest, brakes when either is older than ``mpc.max_age`` or
    missing, and otherwise steps :class:`FollowerController` (``from_config``).

    Parameters
    ----------
    cfg : Config
    robot : str
        The follower it drives.
    rng : numpy.random.Generator
        Unused: the hybrid MPC draws nothing.
    time_budget : float, optional
        Seconds a solve may take, overriding the config's (``replay`` passes 0).
    """

    #: it uses the plans it hears over the radio (the run's header says so of kinds that do not)
    uses_plans = True

    def __init__(
        self,
        cfg: Config,
        robot: str,
        rng: np.random.Generator | None = None,
        *,
        time_budget: float | None = None,
    ) -> None:
        self.cfg, self.robot = cfg, robot
        self.ctrl = from_config(cfg, time_budget=time_budget)
        hears = cfg.listening()
        #: what it makes of the plans it hears (None: it hears no one)
        self.plans = PlanUse(cfg, robot) if robot in hears else None
        #: whether anyone hears it (then its decisions carry their plan)
        self.sends = any(robot in v for v in hears.values())
        #: whom it follows: the predecessor, or its parking point out of the chain
        self._following: Any = None

    def warm_up(self) -> None:
        """Build the solver's caches now, not in the first ticks (:meth:`FollowerController.warm_up`)."""
        self.ctrl.warm_up()

    def record_command(self, t: float, omega: np.ndarray) -> None:
        """The command sent at ``t`` [s] was ``omega`` [rad/s] (for delay compensation)."""
        self.ctrl.record_command(t, omega)

    def _others(self, obs: Observation) -> dict[str, Any]:
        """The newest frame of every other robot it sees, not older than ``mpc.max_age``, by name."""
        out = {}
        for r in sorted(obs.frames):
            f = obs.latest(r) if r not in (obs.robot, obs.predecessor) else None
            if f is not None and obs.t - f["t"] <= self.cfg.mpc.max_age:
                out[r] = f
        return out

    def decide(self, obs: Observation) -> Decision:
        """Brake on a missing or stale view; otherwise solve the MPC (see the class docstring)."""
        ctrl, t = self.ctrl, obs.t
        # The distances of this step [m]: Eq. 13's margin, and the desired one (spacing policy).
        diag: dict = {"margin": ctrl.params.margin}
        d_des = ctrl.params.desired_distance(ctrl.omega_prev)
        lead_plan, role = None, obs.extra.get("role")
        if self.plans is not None and role is None:  # (out of the chain: no predecessor to predict)
            lead_plan, said = self.plans.prediction(obs, d_des)
            diag.update(said)
        own, lead = obs.latest(obs.robot), obs.latest(obs.predecessor)
        following = obs.predecessor if role is None else (role, tuple(obs.extra.get("park") or ()))
        if following != self._following:
            # A chain change (issue 27): the old predecessor's positions say nothing of the new
            # one's velocity, and its trail is not the new one's path.
            ctrl.forget_predecessor()
            self._following = following
        if role is not None:  # a maneuver (issue 27): out of the chain, to a parking point or parked
            lead = leave_point(own, obs.extra.get("park"), d_des, t) if role == "leaving" else None
            if lead is None:
                diag.update(feasible=True, cost=None, modes=[], qps=0, status="parked")
                return Decision(tuple(ctrl.brake(t).tolist()), d_des, diag)
        extra_gap = float(obs.extra.get("opening", 0.0)) * (d_des + 2 * self.cfg.world.robot_radius)
        if own is None or lead is None:
            diag.update(feasible=False, cost=None, modes=[], qps=0, status="no_observation")
            return Decision(tuple(ctrl.brake(t).tolist()), d_des, diag)
        if max(t - own["t"], t - lead["t"]) > self.cfg.mpc.max_age:
            # The view of itself or its predecessor is too old: brake.
            diag.update(
                feasible=False, cost=None, modes=[], qps=0, status="stale", own_t=own["t"], lead_t=lead["t"]
            )
            return Decision(tuple(ctrl.brake(t).tolist()), d_des, diag)
        if role is None:
            lead_xy, used = smooth_frames(obs.frames[obs.predecessor], self.cfg.mpc.lead_window)
        else:
            lead_xy, used = np.array([lead["x"], lead["y"]]), []
        seen = self._others(obs) if ctrl.avoid == "all" else {}
        step = ctrl.step(
            np.array([own["x"], own["y"], own["theta"]]),
            lead_xy,
            now=t,
            own_t=own["t"],
            lead_t=lead["t"],
            others=[(f["x"], f["y"]) for f in seen.values()],
            lead_plan=lead_plan,
            extra_gap=extra_gap,
        )
        sol = step.solution
        reference, planned = step.world_poses()  # (its diagnostics' positions, and the plan it sends)
        diag.update(
            feasible=bool(sol.feasible),
            cost=sol.cost if sol.feasible else None,
            modes=list(sol.modes),
            qps=int(sol.qps),
            reference=reference,
            predicted=[row[:2] for row in planned],
            optimal=sol.optimal,
            solver_ms=sol.solve_time * 1e3,
            own_t=own["t"],
            lead_t=lead["t"],
            pose=step.own_pose.tolist(),
            held_back=step.held_back,
            lead_frames=used,
        )
        if ctrl.avoid == "all":
            diag["others"] = {r: f["t"] for r, f in seen.items()}  # the frames guarded against
        plan = np.array(planned) if self.sends else None
        return Decision((float(step.omega[0]), float(step.omega[1])), d_des + extra_gap, diag, plan)
