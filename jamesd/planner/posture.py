"""The ``ik`` planner: a goal posture by inverse kinematics, then a joint-space move at the speed bound.

No controller can reach a target from posture q₀ before T_lb = min over postures q* that put the hand on the target
of maxⱼ |q*ⱼ − q₀ⱼ| / q̇_max (the joints' speed bound, here 25 °/s). This planner aims at that bound:

1. **Goal posture** (:class:`GoalPosture`): the q* of T_lb, found incrementally, a few kinematics evaluations per
   tick. Each iteration takes a damped least-squares step toward the target (the row space of the Jacobian) and,
   with more joints than the task's 3 coordinates, a step along the Jacobian's null space that minimises the
   largest joint displacement from the planned posture — a one-dimensional minimax problem per null-space
   direction, solved exactly (the maximum of |dⱼ + s·nⱼ| is convex and piecewise linear in s). The search keeps
   the joints inside their limits shrunk by the safety layer's deceleration margin, so that a straight move
   between two such postures never enters a margin (the box minus its margin is convex) and the limit clamp never
   bends it; only a target that no posture there reaches is sought in the full range.
2. **Joint move** (:class:`JointMove`): the planned posture q_p runs to q* along the straight joint-space line, the
   bottleneck joint (the one with the farthest to go) at the speed bound, every other joint in proportion, so all
   arrive together (the path that attains T_lb), with the acceleration bounded by ``accel`` (the velocity vector
   changes by at most accel·dt per tick, on every joint) and the deceleration timed to stop on q*: speed
   min(q̇_max, √(2·accel·D), D/τ) along the line, D the bottleneck's remaining distance. A moving goal adds its
   own joint velocity (the target's velocity through the pseudo-inverse at q*) as feed-forward. The command is
   the planned velocity plus ``feedback``·(q_p − q) (the boards' lag made up), scaled as a whole vector to
   q̇_max: the direction is kept.

The plan never runs more than ``lead_max_rad`` ahead of the measured posture: an arm slower than planned (the
boards' speed cap, a load, a blocked joint) is waited for. Any number of joints (the Jacobian is 3×n); pure and
deterministic. Units: rad, rad/s, m, m/s, s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from scipy.linalg import lapack

from jamesd.control.ik import halton  # the seeds: the reachability check's quasi-random postures

TASK_DIM = 3  # the hand position (m)
_EYE3 = np.eye(TASK_DIM)
_LAMBDA_START = 1e-4  # initial LM damping λ (m², added to J Jᵀ)
_LAMBDA_MIN = 1e-12
_LAMBDA_MAX = 1.0  # rejected steps raised λ this far (steps ~10× shorter than Gauss–Newton's): stalled
_GAIN_MIN_M = 1e-6  # a search step gaining less than max(this, _GAIN_MIN_REL·residual) with λ ≤ _LAMBDA_GN: stalled
_GAIN_MIN_REL = 1e-3
_LAMBDA_GN = 1e-3
_CONVERGED_RAD = 1e-7  # a proposed step this small (max over joints): the run has converged
_READY_RAD = 1e-4  # a null-space step this small, the hand within tol_m: the goal is found


class Kinematics(Protocol):
    """What the planner needs of the arm's kinematics (``ArmKinematics``)."""

    def fk(self, q: np.ndarray) -> np.ndarray: ...

    def fk_jac(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def minimax_line(d: np.ndarray, n: np.ndarray, s_lo: float, s_hi: float) -> float:
    """The s in [s_lo, s_hi] that minimises maxⱼ |dⱼ + s·nⱼ| (d, n [m]; s_lo ≤ s_hi).

    The objective is the upper envelope of the 2m lines ±(dⱼ + s·nⱼ), convex and piecewise linear: its minimum is
    at an end of the interval or where two of the lines cross, so every crossing inside is a candidate.
    """
    a = np.concatenate([n, -n])
    b = np.concatenate([d, -d])
    da = a[:, None] - a[None, :]
    db = b[None, :] - b[:, None]
    crossing = da != 0.0  # parallel lines never cross (and no division by 0: no np.errstate, ~10 µs a call)
    s = db[crossing] / da[crossing]
    s = s[(s > s_lo) & (s < s_hi)]  # (NaN compares False)
    cand = np.concatenate([s, [s_lo, s_hi]])
    vals = np.abs(d[None, :] + cand[:, None] * n[None, :]).max(axis=1)
    return float(cand[int(np.argmin(vals))])


class GoalPosture:
    """The posture that reaches the target with the smallest largest joint displacement, a little per tick.

    Three phases per target:

    * **search**: a projected Levenberg–Marquardt run on |fk(q) − target|² inside the joint box (joints at a bound
      that the descent pushes outward are held: the active set; a trial that leaves the hand farther from the
      target is rejected and the damping raised), from the planned posture; a run that stalls short of the target
      (a local minimum at the limits) goes on from mid-range and a few quasi-random postures, first inside the
      margins, then in the full range; a target no seed reaches gets the nearest posture found;
    * **refine** (once the hand is within ``refine_m``): Gauss–Newton steps that keep it on the target plus, with
      more joints than 3, the exact null-space minimax step (module docstring), its trust region halved whenever
      the largest displacement does not shrink, until the null-space step is below 1e-4 rad;
    * **track** (the goal is ``ready``): a target moving by less than ``restart_m`` per update is followed by
      damped least-squares steps from the goal (the minimum-norm joint change: no null-space motion, so the goal
      moves smoothly with the target).

    Args:
        kin: the arm's kinematics.
        q_min, q_max: the joint limits [n] (rad).
        margin_rad: the search stays this far inside the limits while that reaches the target (rad; the safety
            layer's deceleration margin).
        evaluations_per_tick: kinematics evaluations per :meth:`update` (the work bound); none once converged
            (until the target moves).
        restart_m: a target that jumps farther than this starts a new search from the planned posture (m).
        tol_m: the hand within this of the target counts as reached (m).
        trust_rad: the largest joint step of one iteration (rad).
        n_seeds: quasi-random seeds after the planned posture and mid-range.
        max_refine: refine iterations at most.
        sigma_bar, k_bar: the adaptive damping, eq. (7) of the paper, of the pseudo-inverse that maps the target's
            velocity to the goal's (m/rad, m²).

    After :meth:`update`: ``q`` [n] (rad, the goal posture), ``residual_m`` (the hand's distance to the target at
    it), ``ready`` (the goal is found), ``converged`` (tracking, nothing left to do), ``full_range`` (the goal
    needed the margins), ``evaluations`` (since construction), ``restarts`` (searches started by a jump).
    """

    SEARCH, REFINE, TRACK = "search", "refine", "track"

    def __init__(self, kin: Kinematics, q_min: Sequence[float] | np.ndarray, q_max: Sequence[float] | np.ndarray,
                 *, margin_rad: float = 0.0, evaluations_per_tick: int = 4, restart_m: float = 0.02,
                 tol_m: float = 2e-5, refine_m: float = 2e-3, trust_rad: float = 0.3, n_seeds: int = 4,
                 max_refine: int = 40, sigma_bar: float = 0.02, k_bar: float = 1e-3) -> None:
        self.kin = kin
        self.q_min = np.array(q_min, dtype=float)
        self.q_max = np.array(q_max, dtype=float)
        n = self.q_min.shape[0]
        if not (self.q_min.shape == self.q_max.shape == (n,) and n >= 1 and np.all(self.q_min < self.q_max)):
            raise ValueError("goal posture: the joint limits must be two vectors with q_min < q_max")
        if evaluations_per_tick < 1 or n_seeds < 0 or max_refine < 0:
            raise ValueError("goal posture: evaluations_per_tick must be >= 1, n_seeds and max_refine >= 0")
        for name, v in (("restart_m", restart_m), ("tol_m", tol_m), ("refine_m", refine_m),
                        ("trust_rad", trust_rad), ("sigma_bar", sigma_bar), ("k_bar", k_bar)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"goal posture: {name} must be > 0, not {v!r}")
        if not (math.isfinite(margin_rad) and margin_rad >= 0.0):
            raise ValueError(f"goal posture: margin_rad must be >= 0, not {margin_rad!r}")
        self.n = n
        m = np.minimum(margin_rad, 0.49 * (self.q_max - self.q_min))  # a margin never empties the box
        self.inner_min = self.q_min + m
        self.inner_max = self.q_max - m
        self.evaluations_per_tick = int(evaluations_per_tick)
        self.restart_m = float(restart_m)
        self.tol_m = float(tol_m)
        self.refine_m = max(float(refine_m), self.tol_m)
        self.trust = float(trust_rad)
        self.max_refine = int(max_refine)
        self.sigma_bar = float(sigma_bar)
        self.k_bar = float(k_bar)
        # seeds after the planned posture, as fractions of the box: mid-range, then quasi-random
        self._fractions = np.vstack([np.full((1, n), 0.5), halton(n_seeds, n)])
        self.q = np.zeros(n)  # the goal: the accepted posture (rad)
        self._x = np.zeros(TASK_DIM)  # its hand (m)
        self._J = np.zeros((TASK_DIM, n))  # its Jacobian (m/rad)
        self._trial = np.zeros(n)  # the posture to evaluate next (rad)
        self._start_q = np.zeros(n)  # the planned posture when the search started (the first seed, rad)
        self._best_q = np.zeros(n)  # the nearest posture found for the target (rad)
        self._best_res = math.inf
        self._lam = _LAMBDA_START
        self._null_trust = self.trust  # the null-space step's trust region (rad)
        self._spread = math.inf  # the accepted posture's largest displacement from q_ref (rad)
        self._goal = np.zeros(TASK_DIM)  # the target (m)
        self._seed = 0  # 0: the planned posture, k ≥ 1: self._fractions[k − 1]
        self._started = False
        self._evaluated = False  # q has been evaluated (x, J, residual_m hold for it)
        self._iter = 0  # iterations in this phase (which null-space direction is next)
        self._pinv = np.zeros((n, TASK_DIM))  # the damped pseudo-inverse at q (rad/m), when _pinv_valid
        self._pinv_valid = False  # computed when goal_velocity asks for it, not at every accepted search step
        self.phase = self.SEARCH
        self.residual_m = math.inf
        self.ready = False
        self.converged = False
        self.full_range = False
        self.evaluations = 0
        self.restarts = 0

    def reset(self) -> None:
        """Forget the target: the next :meth:`update` starts a search from the posture it is given."""
        self._started = False
        self.ready = False
        self.converged = False
        self.residual_m = math.inf

    def update(self, target: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
        """Advance the search for ``target`` [3] (m); ``q_ref`` [n] (rad) is the posture the displacement is
        measured from (the planned one). Returns the goal posture ``q`` (this object's buffer)."""
        d = target - self._goal
        if not self._started or float(d @ d) > self.restart_m ** 2:
            if self._started:
                self.restarts += 1
            self._goal[:] = target
            self._started = True
            self.full_range = False
            self._best_res = math.inf
            self.ready = False
            self._start_q[:] = q_ref
            self._run(0)
        elif not np.array_equal(target, self._goal):
            self._goal[:] = target  # the same target, moved a little: go on from where the search is
            if self._evaluated:
                r = self._goal - self._x
                self.residual_m = math.sqrt(float(r @ r))
                self._propose(q_ref)
            self.converged = False
        budget = 0 if self.converged else self.evaluations_per_tick  # converged on an unmoved target: nothing to do
        for _ in range(budget):
            self._iterate(q_ref)
        return self.q

    def goal_velocity(self, target_velocity: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The goal posture's velocity [n] (rad/s) for a target moving at ``target_velocity`` [3] (m/s): the
        damped pseudo-inverse at the goal times it (the minimum-norm joint velocity), written into ``out``."""
        if not self._pinv_valid:
            self._pseudo_inverse()
            self._pinv_valid = True
        np.dot(self._pinv, target_velocity, out=out)
        return out

    # ----------------------------------------------------------------------------------------------------------
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        return (self.q_min, self.q_max) if self.full_range else (self.inner_min, self.inner_max)

    def _run(self, seed: int) -> None:
        """Start the search's LM run from seed ``seed`` (0: the planned posture at the start of the search)."""
        lo, hi = self._box()
        self._seed = seed
        if seed == 0:
            np.clip(self._start_q, lo, hi, out=self._trial)
        else:
            np.multiply(hi - lo, self._fractions[seed - 1], out=self._trial)
            self._trial += lo
        self._enter(self.SEARCH)
        self._evaluated = False
        self.residual_m = math.inf
        self.q[:] = self._trial

    def _enter(self, phase: str) -> None:
        self.phase = phase
        self._iter = 0
        self._lam = _LAMBDA_START
        self._null_trust = self.trust
        self._spread = math.inf
        self.converged = False

    def _iterate(self, q_ref: np.ndarray) -> None:
        """Evaluate the trial posture, accept or reject it, decide the phase, propose the next trial."""
        x, J = self.kin.fk_jac(self._trial)
        self.evaluations += 1
        self._iter += 1
        r = self._goal - x
        res = math.sqrt(float(r @ r))
        slow = False
        if self.phase == self.REFINE:
            spread = float(np.abs(self._trial - q_ref).max())
            accepted = res <= self.refine_m  # on the target (to second order): keep it, whatever its spread
            if accepted and spread > self._spread * (1.0 + 1e-9):
                self._null_trust *= 0.5  # the minimax step overshot: a smaller one next
            if accepted:
                self._spread = spread
            else:
                self._null_trust *= 0.25
        else:
            accepted = not self._evaluated or res < self.residual_m or (res <= self.tol_m and math.isfinite(res))
            self._lam = max(self._lam / 3.0, _LAMBDA_MIN) if accepted else min(self._lam * 4.0, 1e10)
            # an accepted Gauss–Newton-like step that gains little: far from the target LM converges only
            # linearly, and a target out of reach has a flat valley of nearest postures
            gain = self.residual_m - res if self._evaluated else math.inf
            slow = accepted and gain < max(_GAIN_MIN_M, _GAIN_MIN_REL * res) and self._lam <= _LAMBDA_GN
        if accepted:
            self.q[:] = self._trial
            self._x[:] = x
            self._J[:] = J
            self.residual_m = res
            self._evaluated = True
            self._pinv_valid = False  # a new accepted posture: its pseudo-inverse when goal_velocity asks
            if res < self._best_res:
                self._best_res = res
                self._best_q[:] = self.q
        if self.phase == self.SEARCH and self.residual_m <= self.refine_m:
            self._enter(self.REFINE if self.n > TASK_DIM else self.TRACK)
            self.ready = self.phase == self.TRACK
        step, null = self._propose(q_ref)
        if self.phase == self.REFINE and ((null < _READY_RAD and self.residual_m <= self.tol_m)
                                          or self._iter >= self.max_refine):
            self._enter(self.TRACK)
            self.ready = True
            step, null = self._propose(q_ref)
        if self.phase == self.TRACK:
            self.converged = self.residual_m <= self.tol_m and step < _CONVERGED_RAD
        elif self.phase == self.SEARCH and (step < _CONVERGED_RAD or self._lam > _LAMBDA_MAX or slow):
            self._next_seed(q_ref)

    def _next_seed(self, q_ref: np.ndarray) -> None:
        """The run stalled short of the target: the next seed, the full range, or the nearest posture found."""
        if self._seed < self._fractions.shape[0]:
            self._run(self._seed + 1)
        elif not self.full_range:
            self.full_range = True
            self._run(0)
        else:  # nothing reaches it: go as near as the arm can, from the nearest posture found
            self.q[:] = self._best_q
            self._trial[:] = self._best_q
            self._enter(self.TRACK)
            self._evaluated = False
            self.ready = True

    def _pseudo_inverse(self) -> None:
        """The damped pseudo-inverse of the accepted Jacobian (eq. (6)-(7) of the paper), for goal_velocity."""
        U, S, Vt, info = lapack.dgesdd(self._J, compute_uv=1, full_matrices=0)
        if info != 0 or not np.isfinite(S).all():
            self._pinv.fill(0.0)
            return
        k = S.shape[0]
        sigma_min = float(S[TASK_DIM - 1]) if k == TASK_DIM else 0.0
        k2 = 0.0 if sigma_min > self.sigma_bar else (1.0 - (sigma_min / self.sigma_bar) ** 2) * self.k_bar
        w = S / (S * S + k2) if k2 > 0.0 else 1.0 / S
        self._pinv[:] = (Vt.T * w) @ U.T

    def _propose(self, q_ref: np.ndarray) -> tuple[float, float]:
        """The next trial from the accepted posture: a projected LM step toward the target, plus in the refine phase
        the null-space minimax step; returns (the trial's step, its null-space part) (max over joints, rad)."""
        q, J = self.q, self._J
        lo, hi = self._box()
        r = self._goal - self._x
        g = J.T @ r  # the descent direction of |r|²/2 (m²/rad)
        blocked = np.where(g < 0.0, q <= lo, q >= hi)  # at a bound and pushed outward: held
        Jf = J * ~blocked
        trial = self._trial
        lam = self._lam if self.phase != self.REFINE else _LAMBDA_MIN
        _, y, info = lapack.dposv(Jf @ Jf.T + lam * _EYE3, r)
        if info != 0 or not np.isfinite(y).all():
            trial[:] = q
            return 0.0, 0.0
        np.dot(Jf.T, y, out=trial)
        big = float(np.abs(trial).max())
        if big > self.trust:
            trial *= self.trust / big
        trial += q
        np.clip(trial, lo, hi, out=trial)
        null = 0.0
        n_null = self.n - TASK_DIM
        if self.phase == self.REFINE and n_null > 0:
            _, _, Vt, info = lapack.dgesdd(J, compute_uv=1, full_matrices=1)
            if info == 0 and np.isfinite(Vt).all():
                nvec = Vt[TASK_DIM + self._iter % n_null]  # the last n − 3 rows span the null space of J
                s = self._null_step(trial - q_ref, nvec, trial, lo, hi)
                trial += nvec * s
                np.clip(trial, lo, hi, out=trial)
                null = abs(s) * float(np.abs(nvec).max())
        return float(np.abs(trial - q).max()), null

    def _null_step(self, d: np.ndarray, nvec: np.ndarray, qt: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
        """The step s along the null-space direction ``nvec`` minimising the largest displacement |d + s·n|,
        within the limits and the trust region."""
        big = float(np.abs(nvec).max())
        if big < 1e-12:
            return 0.0
        s_lo, s_hi = -self._null_trust / big, self._null_trust / big
        moving = np.abs(nvec) > 1e-12  # (the largest is: at least one)
        nm = nvec[moving]
        a = (lo[moving] - qt[moving]) / nm
        b = (hi[moving] - qt[moving]) / nm
        s_lo = max(s_lo, float(np.minimum(a, b).max()))
        s_hi = min(s_hi, float(np.maximum(a, b).min()))
        if not s_lo <= s_hi:
            return 0.0
        return minimax_line(d, nvec, s_lo, s_hi)


class JointMove:
    """The planned joint motion toward a goal posture: a straight line, the bottleneck joint at the speed bound.

    Two stages, both on the whole joint vector (so that the direction is kept):

    * the **raw plan** q_r runs to the goal along the straight line at speed min(q̇_max, √(2·accel·D), D/τ) of the
      bottleneck joint (D its remaining distance: the fastest speed from which it still stops on the goal at
      ``accel``, then an exponential approach, so it never overshoots), plus the goal's own velocity, its velocity
      changing by at most accel·dt per tick;
    * the **plan** is the raw plan's velocity averaged over the last ``smooth_s`` seconds (a moving average: the
      jerk is at most accel/smooth_s, and a joint whose raw velocity keeps its sign keeps it), integrated. The raw
      plan aims at the goal predicted smooth_s/2 ahead, which the average's delay takes back for a goal moving at
      a steady speed.

    Args:
        n: joints.
        qd_max: the speed bound (rad/s).
        accel: the acceleration bound, per joint (rad/s²).
        smooth_s: the moving average's length (s; accel/jerk for a jerk bound), at least one tick.
        period_s: the tick the average counts in (s).
        tau_s: the time constant of the final exponential approach (s).
        feedback: gain on the planned minus the measured posture (1/s): the boards' lag made up.
        lead_max_rad: the plan runs at most this far ahead of the measured posture (rad, largest joint): beyond, the
            plan (and the raw plan with it) is moved back toward the arm along the line between them.

    State: ``q_plan`` [n] (rad), ``v_plan`` [n] (rad/s), this object's buffers; ``command`` [n] (rad/s), the last
    command; counter ``waits`` (ticks the plan waited for the arm).
    """

    def __init__(self, n: int, qd_max: float, accel: float, smooth_s: float, period_s: float, *,
                 tau_s: float = 0.05, feedback: float = 5.0, lead_max_rad: float = math.radians(0.5)) -> None:
        for name, v in (("qd_max", qd_max), ("accel", accel), ("period_s", period_s), ("tau_s", tau_s),
                        ("lead_max_rad", lead_max_rad)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"joint move: {name} must be > 0, not {v!r}")
        if not (math.isfinite(smooth_s) and smooth_s >= 0.0) or not (math.isfinite(feedback) and feedback >= 0.0):
            raise ValueError(f"joint move: smooth_s and feedback must be >= 0, not {smooth_s!r}, {feedback!r}")
        self.qd_max = float(qd_max)
        self.accel = float(accel)
        self.tau = float(tau_s)
        self.feedback = float(feedback)
        self.lead_max = float(lead_max_rad)
        self.window = max(1, round(smooth_s / period_s))  # ticks averaged
        self.lead_s = 0.5 * (self.window - 1) * period_s  # the average's delay (s)
        self.q_plan = np.zeros(n)
        self.v_plan = np.zeros(n)
        self.command = np.zeros(n)
        self._q_raw = np.zeros(n)
        self._v_raw = np.zeros(n)
        self._ring = np.zeros((self.window, n))  # the raw velocities of the last ticks
        self._sum = np.zeros(n)
        self._slot = 0
        self._d = np.zeros(n)
        self._v = np.zeros(n)
        self.waits = 0

    def reset(self, q: np.ndarray) -> None:
        """Plan from the measured posture ``q`` [n] (rad), at rest."""
        self.q_plan[:] = q
        self._q_raw[:] = q
        self.v_plan.fill(0.0)
        self._v_raw.fill(0.0)
        self._ring.fill(0.0)
        self._sum.fill(0.0)
        self._slot = 0

    def step(self, q: np.ndarray, q_goal: np.ndarray, qd_goal: np.ndarray, dt: float) -> np.ndarray:
        """One tick of ``dt`` s: the joint-velocity command [n] (rad/s, |·| ≤ qd_max) from the measured posture q,
        toward ``q_goal`` [n] (rad) moving at ``qd_goal`` [n] (rad/s). Returns this object's ``command``."""
        # -- the plan stays within lead_max of the arm (the whole vector shifted back: the direction kept), so that
        # an arm slower than planned (the boards' speed cap, a load) is waited for instead of run away from
        e = np.subtract(self.q_plan, q, out=self._d)
        far = float(np.abs(e).max())
        if far > self.lead_max:
            e *= 1.0 - self.lead_max / far
            self.q_plan -= e
            self._q_raw -= e
            self.waits += 1
        # -- the raw plan: toward the goal predicted lead_s ahead
        d = self._d
        np.multiply(qd_goal, self.lead_s, out=d)
        d += q_goal
        d -= self._q_raw
        dist = float(np.abs(d).max())  # the bottleneck joint's remaining distance (rad)
        v = self._v  # the desired velocity
        v[:] = qd_goal
        if dist > 0.0:
            a = self.accel
            speed = min(self.qd_max, math.sqrt(2.0 * a * dist + 0.25 * a * a * dt * dt) - 0.5 * a * dt,
                        dist / max(self.tau, dt))
            v += d * (speed / dist)
        _scale_to(v, self.qd_max)
        v -= self._v_raw  # the acceleration bound, on the whole vector
        _scale_to(v, self.accel * dt)
        self._v_raw += v
        self._q_raw += self._v_raw * dt
        # -- the plan: the moving average of the raw velocity
        ring = self._ring[self._slot]
        self._sum -= ring
        ring[:] = self._v_raw
        self._sum += ring
        self._slot = (self._slot + 1) % self.window
        np.multiply(self._sum, 1.0 / self.window, out=self.v_plan)
        # -- the command: the plan's velocity plus the feedback, whose gain fades out as the plan nears the speed
        # bound (there the sum would be clipped, and the clip's onset and release would be kinks in the command)
        cmd = self.command
        np.subtract(self.q_plan, q, out=cmd)
        cmd *= self.feedback * max(0.0, 1.0 - float(np.abs(self.v_plan).max()) / self.qd_max)
        cmd += self.v_plan
        _scale_to(cmd, self.qd_max)
        self.q_plan += self.v_plan * dt
        return cmd


def _scale_to(v: np.ndarray, bound: float) -> None:
    """Scale ``v`` in place so that maxⱼ |vⱼ| ≤ bound (the direction kept)."""
    big = float(np.abs(v).max())
    if big > bound:
        v *= bound / big


class PosturePlanner:
    """The ``ik`` planner: :class:`GoalPosture` + :class:`JointMove`, ``step(q, target, target_velocity, dt) -> qd``.

    Args:
        kin: the arm's kinematics; q_min, q_max: the joint limits [n] (rad).
        qd_max: the speed bound (rad/s); accel: the move's acceleration bound (rad/s²).
        margin_rad: the safety layer's deceleration margin (rad): goals are sought that far inside the limits.
        evaluations_per_tick, tau_s, feedback, lead_max_rad: see :class:`GoalPosture` and :class:`JointMove`.

    After :meth:`step`: ``q_plan``, ``v_plan`` (the planned joint motion: the state's x_ref is its forward
    kinematics), ``goal`` (the goal posture). Counter ``planner_steps`` (ticks planned).
    """

    def __init__(self, kin: Kinematics, q_min: Sequence[float] | np.ndarray, q_max: Sequence[float] | np.ndarray,
                 qd_max: float, accel: float, jerk: float, period_s: float, *, margin_rad: float = 0.0,
                 evaluations_per_tick: int = 4, tau_s: float = 0.05, feedback: float = 5.0,
                 lead_max_rad: float = math.radians(0.5)) -> None:
        self.goal = GoalPosture(kin, q_min, q_max, margin_rad=margin_rad, evaluations_per_tick=evaluations_per_tick)
        if not (math.isfinite(jerk) and jerk > 0.0):
            raise ValueError(f"ik planner: jerk must be > 0, not {jerk!r}")
        self.move = JointMove(self.goal.n, qd_max, accel, accel / jerk, period_s, tau_s=tau_s, feedback=feedback,
                              lead_max_rad=lead_max_rad)
        self.q_plan = self.move.q_plan
        self.v_plan = self.move.v_plan
        self._qd_goal = np.zeros(self.goal.n)
        self.planner_steps = 0

    def reset(self, q: np.ndarray) -> None:
        """Start planning from the measured posture ``q`` [n] (rad), at rest (activation, resume)."""
        self.goal.reset()
        self.move.reset(q)

    def step(self, q: np.ndarray, target: np.ndarray, target_velocity: np.ndarray, dt: float) -> np.ndarray:
        """This tick's joint-velocity command [n] (rad/s) from the measured posture q [n] (rad), the target [3]
        (m) and its velocity [3] (m/s); the returned array is this object's buffer."""
        goal = self.goal
        q_goal = goal.update(target, self.q_plan)
        if goal.ready:
            qd_goal = goal.goal_velocity(target_velocity, self._qd_goal)
        else:  # still searching (a new target): no move toward a posture that may not be the goal
            q_goal = self.q_plan
            qd_goal = self._qd_goal
            qd_goal.fill(0.0)
        self.planner_steps += 1
        return self.move.step(q, q_goal, qd_goal, dt)
