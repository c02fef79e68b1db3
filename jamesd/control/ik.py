"""Reachability of a Cartesian target inside the joint limits: a bounded least-squares IK run a little per tick.

The state's ``reachable`` field (docs/zenoh.md) answers: does some posture q with q_min ≤ q ≤ q_max (the configured
limits, not the safety layer's avoidance margin) put the hand within ``tol_m`` (2 mm) of the target?
:class:`ReachabilityCheck` decides it by minimising |fk(q) − p|² over the joint box with a projected
Levenberg–Marquardt method from a few fixed seeds — the current posture, the previous solution, mid-range and a few
quasi-random (Halton) postures — and spreads the work over the ticks: each :meth:`ReachabilityCheck.update` does
at most ``evaluations_per_update`` kinematics evaluations (one LM iteration each), and none when it starts a new
search: that update only sets up the seeds, because the tick that takes a new target is also the one whose
planner replans on it (the tick benchmark's slowest ticks were those: a new target's μ0 plus two evaluations).

* True as soon as some posture inside the limits is within ``tol_m`` (the current hand counts);
* False only once every seed has converged (or used its ``max_iterations``) with the best residual above it;
* while it works, the last verdict stands (True before the first one: a target is taken as reachable until the
  search has shown otherwise).

A target that jumps by more than ``restart_m`` between two updates restarts the search; a slowly moving target
keeps it going and, once decided, is followed by warm-started iterations from the previous solution (a drift into
or out of reach changes the verdict).

Deterministic: the same calls give the same verdicts. Units: m, rad.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from scipy.linalg import lapack

from jamesd.control.safety import check_joint_limits

_EYE3 = np.eye(3)
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97)
_LAMBDA_START = 1e-4  # initial LM damping λ (m²: it is added to J Jᵀ, J in m/rad)
_LAMBDA_MIN = 1e-12
_LAMBDA_MAX = 1e2  # no descent found even with steps of ~|Jᵀr|/λ: the seed has converged
_STEP_MIN_RAD = 1e-10  # a projected step this small (max over joints): converged
# An accepted step that brings the hand less than max(_GAIN_MIN_M, _GAIN_MIN_REL·residual) closer, with λ at most
# _LAMBDA_CONVERGED (a Gauss–Newton-like step, not a damped one): converged. Far from the target (a large residual)
# Gauss–Newton converges only linearly; the verdict needs the distance to tens of µm, not to the last nm.
_GAIN_MIN_M = 1e-6
_GAIN_MIN_REL = 1e-3
_LAMBDA_CONVERGED = 1e-3


class Kinematics(Protocol):
    """What the check needs of the arm's kinematics (``ArmKinematics``)."""

    def fk(self, q: np.ndarray) -> np.ndarray: ...

    def fk_jac(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def halton(count: int, dim: int) -> np.ndarray:
    """The first ``count`` points of the Halton sequence in [0, 1)^dim (radical inverses in the first primes)."""
    if dim > len(_PRIMES):
        raise ValueError(f"halton: at most {len(_PRIMES)} dimensions")
    out = np.zeros((count, dim))
    for j, base in enumerate(_PRIMES[:dim]):
        for i in range(count):
            k, f, r = i + 1, 1.0, 0.0  # skip the origin
            while k > 0:
                f /= base
                r += f * (k % base)
                k //= base
            out[i, j] = r
    return out


class _Seed:
    """One projected Levenberg–Marquardt run on |fk(q) − p|² inside the joint box."""

    def __init__(self, q: np.ndarray) -> None:
        self.trial = q.copy()  # the posture to evaluate next (inside the box)
        # the accepted posture, its hand position (m) and Jacobian (m/rad): set together, None before the first
        self.q: np.ndarray | None = None
        self.x: np.ndarray | None = None
        self.J: np.ndarray | None = None
        self.residual = math.inf  # |x − p| of the accepted posture (m)
        self.lam = _LAMBDA_START
        self.iterations = 0
        self.converged = False


class ReachabilityCheck:
    """Is there a posture inside the joint limits that puts the hand within ``tol_m`` of the target?

    Args:
        kin: the arm's kinematics (``fk(q) -> x [3]``, ``fk_jac(q) -> (x [3], J [3, n])``, new arrays).
        q_min, q_max: the configured joint limits [n] (rad).
        tol_m: reach tolerance (m).
        evaluations_per_update: kinematics evaluations (LM iterations) per :meth:`update`, the work bound.
        max_iterations: evaluations per seed before it counts as converged.
        n_quasi_random: Halton seeds inside the limits (besides the current posture, the previous solution and
            mid-range).
        restart_m: a target that moves farther than this between two updates restarts the search (m).

    Attributes (after each update): ``verdict`` (the last result), ``best_q`` (the posture of the smallest residual
    found for the current target, rad, or None), ``best_residual_m``, ``searching`` (the search for the current
    target is still running), ``evaluations`` (kinematics evaluations since construction).
    """

    def __init__(self, kin: Kinematics, q_min: Sequence[float] | np.ndarray, q_max: Sequence[float] | np.ndarray,
                 tol_m: float = 0.002, *, evaluations_per_update: int = 2, max_iterations: int = 30,
                 n_quasi_random: int = 4, restart_m: float = 0.01) -> None:
        self.q_min, self.q_max = check_joint_limits(q_min, q_max)
        if not (math.isfinite(tol_m) and tol_m > 0.0):
            raise ValueError(f"tol_m must be a positive distance in metres, not {tol_m!r}")
        if not (math.isfinite(restart_m) and restart_m > 0.0):
            raise ValueError(f"restart_m must be a positive distance in metres, not {restart_m!r}")
        if evaluations_per_update < 1 or max_iterations < 1 or n_quasi_random < 0:
            raise ValueError("evaluations_per_update and max_iterations must be >= 1, n_quasi_random >= 0")
        self.kin = kin
        self.n_joints = int(self.q_min.shape[0])
        self.tol_m = float(tol_m)
        self.restart_m = float(restart_m)
        self.evaluations_per_update = int(evaluations_per_update)
        self.max_iterations = int(max_iterations)
        span = self.q_max - self.q_min
        self._fixed_seeds = [0.5 * (self.q_min + self.q_max)]
        self._fixed_seeds += list(self.q_min + halton(n_quasi_random, self.n_joints) * span)
        self._goal = np.zeros(3)  # the target the residuals refer to (m)
        self._started = False  # a search has started for the current target
        self._seeds: list[_Seed] = []  # every seed of the current search
        self._queue: list[_Seed] = []  # seeds still to run, the running one first
        self._track: _Seed | None = None  # after a search: warm-started iterations from the best posture
        self._best_seed: _Seed | None = None
        self.verdict: bool | None = None
        self.best_q: np.ndarray | None = None
        self.best_residual_m = math.inf
        self.searching = False
        self.evaluations = 0

    def reset(self) -> None:
        """Forget the target, the search and the verdict."""
        self._started = False
        self._seeds = []
        self._queue = []
        self._track = None
        self._best_seed = None
        self.verdict = None
        self.best_q = None
        self.best_residual_m = math.inf
        self.searching = False

    def update(self, target: np.ndarray | None, q: np.ndarray) -> bool | None:
        """Advance the check by a bounded amount of work: the verdict for ``target`` [3] (m) at posture q [n] (rad).

        Returns None without a (finite) target, else the current verdict (see the module docstring).
        """
        p = None if target is None else np.asarray(target, dtype=float).tolist()  # 3 floats: no array arithmetic
        if p is None or not all(map(math.isfinite, p)):
            self.reset()
            return None
        moved = math.dist(p, self._goal.tolist())  # how far the target moved since the previous update (m)
        budget = self.evaluations_per_update
        if not self._started or moved > self.restart_m:
            self._start(target, q)  # a new target (a jump): only the seeds this tick (see the module docstring)
            budget = 0
        elif moved > 0.0:
            self._move_goal(target)  # the same target, moving slowly
            if self.best_residual_m <= self.tol_m and self._best_seed is not None:
                self._found(self._best_seed)  # a posture already evaluated reaches the moved target
        while budget > 0 and self._queue:
            budget -= 1
            self._iterate(self._queue[0])
        track = self._track
        if not self._queue and track is not None and not track.converged and budget > 0:
            self._iterate(track)  # decided: follow the moving target from the previous solution
            if self.verdict and track.residual > self.tol_m:
                self._start(self._goal, q)  # that solution no longer reaches the target: search again
        if self.verdict is None:
            self.verdict = True
        return self.verdict

    def _start(self, target: np.ndarray, q: np.ndarray) -> None:
        """A new search for ``target``: the current posture (clipped to the limits), the previous solution,
        mid-range and the quasi-random seeds, in that order."""
        self._goal[:] = target
        self._started = True
        current = np.minimum(np.maximum(np.asarray(q, dtype=float), self.q_min), self.q_max)
        starts = [np.where(np.isfinite(current), current, self._fixed_seeds[0])]
        if self.best_q is not None:
            starts.append(self.best_q)
        unique: list[np.ndarray] = []
        seen: set[tuple[float, ...]] = set()
        for s in (*starts, *self._fixed_seeds):  # the same posture twice would do the same work twice
            key = tuple(s.tolist())
            if key not in seen:
                seen.add(key)
                unique.append(s)
        self._seeds = [_Seed(s) for s in unique]
        self._queue = list(self._seeds)
        self._track = None
        self._best_seed = None
        self.best_q = None
        self.best_residual_m = math.inf
        self.searching = True

    def _move_goal(self, target: np.ndarray) -> None:
        """The target moved a little: the seeds' residuals and next steps refer to the new one."""
        self._goal[:] = target
        self.best_residual_m = math.inf
        for seed in self._seeds:
            if seed.q is None:
                continue
            d = seed.x - self._goal
            seed.residual = math.sqrt(float(d @ d))  # the same posture, the moved target
            self._note_best(seed)
            if seed is self._track or seed in self._queue:
                seed.converged = False
                if seed is self._track:
                    seed.iterations = 0
                    seed.lam = _LAMBDA_START
                self._propose(seed)

    def _note_best(self, seed: _Seed) -> None:
        if seed.q is not None and seed.residual < self.best_residual_m:
            self.best_residual_m = seed.residual
            self.best_q = seed.q.copy()
            self._best_seed = seed

    def _iterate(self, seed: _Seed) -> None:
        """One LM iteration of ``seed``: evaluate its trial posture, accept or reject it, propose the next one."""
        x, J = self.kin.fk_jac(seed.trial)
        self.evaluations += 1
        seed.iterations += 1
        d = x - self._goal
        residual = math.sqrt(float(d @ d))
        gain = seed.residual - residual
        if residual < seed.residual:  # accept (a NaN residual is never accepted)
            seed.q = seed.trial.copy()
            seed.x, seed.J, seed.residual = x, J, residual
            seed.lam = max(seed.lam / 3.0, _LAMBDA_MIN)
            self._note_best(seed)
        else:
            seed.lam *= 4.0
        if seed.residual <= self.tol_m:
            self._found(seed)
            return
        step = self._propose(seed)
        small_gain = (0.0 <= gain < max(_GAIN_MIN_M, _GAIN_MIN_REL * seed.residual)
                      and seed.lam <= _LAMBDA_CONVERGED)
        if (seed.q is None or seed.lam > _LAMBDA_MAX or step < _STEP_MIN_RAD or small_gain
                or seed.iterations >= self.max_iterations):
            self._finish(seed)

    def _propose(self, seed: _Seed) -> float:
        """The next trial posture of ``seed`` (projected LM step on the joints free to move); returns its size."""
        if seed.q is None:
            return 0.0
        r = seed.x - self._goal
        g = seed.J.T @ r  # gradient of |r|²/2 (m²/rad)
        # joints at a limit that the descent direction −g pushes outward stay put (the active set): their
        # columns are zeroed, so the step leaves them alone
        blocked = np.where(g > 0.0, seed.q <= self.q_min, seed.q >= self.q_max)
        Jf = seed.J * ~blocked
        # (Jfᵀ Jf + λ I)⁻¹ Jfᵀ r = Jfᵀ (Jf Jfᵀ + λ I)⁻¹ r: a 3×3 positive definite solve for any number of joints
        _, y, info = lapack.dposv(Jf @ Jf.T + seed.lam * _EYE3, r)
        if info != 0:  # not finite
            seed.trial = seed.q
            return 0.0
        trial = seed.q - Jf.T @ y
        np.minimum(trial, self.q_max, out=trial)
        np.maximum(trial, self.q_min, out=trial)
        seed.trial = trial
        return float(np.abs(trial - seed.q).max())

    def _found(self, seed: _Seed) -> None:
        self.verdict = True
        self._queue = []
        seed.converged = True
        self._track = seed
        self.searching = False

    def _finish(self, seed: _Seed) -> None:
        """``seed`` has converged (or used its iterations): drop it; with no seed left, the verdict is False."""
        seed.converged = True
        if seed is self._track:
            return
        self._queue.pop(0)
        if not self._queue:
            self.searching = False
            self.verdict = self.best_residual_m <= self.tol_m
            self._track = self._best_seed  # followed from its posture when the target moves
            if self._track is not None:
                self._track.converged = True
