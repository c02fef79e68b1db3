"""Closed-loop inverse kinematics, paper section IV: DLS inverse, adaptive damping, null space, PI regulator.

One tick turns the Cartesian reference (x*, x*dot) and the measured hand position x, Jacobian J and joint angles
q into a joint-velocity command (all SI: m, m/s, rad, rad/s, s), for any number of joints n (the length of the
joint limits) and a 3-D task, so J is 3×n:

* eq. (10), PI regulator on e = x* − x:   v = x*dot + K_e·τ_e·e + K_e·∫e dt
* eq. (6),  DLS inverse + null space:     qdot* = Jᵀ (J Jᵀ + k² I)⁻¹ v + P_N qdot_a
* eq. (7),  adaptive damping:             k² = 0 if σ_min > σ̄, else (1 − (σ_min/σ̄)²)·k̄
* qdot_a: gradient of Liégeois' joint-range distance w(q) = −(1/2n) Σ ((q_i − q̄_i)/(q_max,i − q_min,i))²,
  which pulls every joint toward the middle of its range without moving the hand.

Everything comes from one SVD of J = U Σ Vᵀ: σ_min is its third singular value (0 with fewer than 3 joints), the
DLS inverse is V diag(σ/(σ² + k²)) Uᵀ, and the exact null-space projector P_N = I − J⁺J = V_N V_Nᵀ with V_N the
n − 3 right singular vectors beyond the rank (none, no null motion, while det(J Jᵀ) = Π σ² < 1e-24: the rank
is numerically deficient). ``null_projector = "damped"`` uses the paper's literal P_N = I − J_DLS J instead,
which with k² > 0 is not a projector and leaks qdot_a into the hand motion (see docs/clik.md).

With the safety layer's per-joint velocity intervals (``bounds``), a joint whose solution would be clamped by its
limit is held at its bound and the others are solved again for the rest of v (docs/clik.md).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence

import numpy as np
from scipy.linalg import lapack

from jamesd.config import CLIKConfig
from jamesd.control.safety import check_joint_limits

TASK_DIM = 3  # the hand position x (m)
# Below this det(J Jᵀ) = Π σ_i² (m⁶/rad⁶) the rank of J is numerically deficient: no null motion.
_NULL_DET_MIN = 1e-24
_SIGMA_OVERFLOW = math.sqrt(sys.float_info.max)  # a singular value whose square overflows (m/rad)

NULL_PROJECTORS = ("exact", "damped")


def adaptive_damping(sigma_min: float, k_bar: float, sigma_bar: float) -> float:
    """Eq. (7): the DLS damping k² (m²/rad²) from the smallest singular value σ_min of J (m/rad)."""
    if sigma_min > sigma_bar:
        return 0.0
    r = sigma_min / sigma_bar
    return (1.0 - r * r) * k_bar


def _sigma_min(S: np.ndarray) -> float:
    """σ_min (m/rad) from the singular values of a 3×n J: the third one, 0 when n < 3 (J Jᵀ is then singular)."""
    return float(S[TASK_DIM - 1]) if S.shape[0] == TASK_DIM else 0.0


def jacobian_sigma_min(J: np.ndarray) -> float:
    """Smallest singular value σ_min (m/rad) of a 3×n Jacobian, i.e. √λ_min(J Jᵀ); NaN if J is not finite."""
    J = np.asarray(J, dtype=float)
    if not np.isfinite(J).all():
        return math.nan
    return _sigma_min(np.linalg.svd(J, compute_uv=False))


def _dls_solve(J: np.ndarray, v: np.ndarray, qdot_a: np.ndarray, k_bar: float, sigma_bar: float, exact_null: bool,
               out: np.ndarray) -> tuple[float, float]:
    """Eq. (6) with eq. (7) for a 3×m J, written into ``out`` [m]; returns (k² m²/rad², σ_min m/rad).

    A non-finite J, or one whose J Jᵀ overflows, gives NaN everywhere; a non-finite v or qdot_a gives a
    non-finite command.
    """
    if not np.isfinite(J).all():  # (LAPACK's SVD may never return on an infinite entry)
        out.fill(math.nan)
        return math.nan, math.nan
    # LAPACK's SVD directly (what numpy.linalg.svd calls, without its ~8 µs of argument checks): U [3, 3], S [r],
    # Vt [m, m], r = min(3, m)
    U, S, Vt, info = lapack.dgesdd(J, compute_uv=1, full_matrices=1)
    if info != 0 or not S[0] < _SIGMA_OVERFLOW:  # failed, or J Jᵀ overflows
        out.fill(math.nan)
        return math.nan, math.nan
    r = S.shape[0]
    sigma_min = _sigma_min(S)
    k2 = adaptive_damping(sigma_min, k_bar, sigma_bar)
    # Right-hand side: v for the exact projector; v − J qdot_a for the damped one, since then
    # qdot = J_DLS v + (I − J_DLS J) qdot_a = J_DLS (v − J qdot_a) + qdot_a.
    rhs = v if exact_null else v - J @ qdot_a
    # J_DLS rhs = Jᵀ (J Jᵀ + k² I)⁻¹ rhs = V diag(σ/(σ² + k²)) Uᵀ rhs (k² > 0 wherever a σ can be 0)
    np.dot(Vt[:r].T, S / (S * S + k2) * (U[:, :r].T @ rhs), out=out)
    if not exact_null:
        out += qdot_a
    elif r == TASK_DIM and float(S[0] * S[1] * S[2]) ** 2 > _NULL_DET_MIN:
        null = Vt[TASK_DIM:]  # orthonormal basis of ker J [m − 3, m]: P_N = I − J⁺J = nullᵀ null
        out += null.T @ (null @ qdot_a)
    return k2, sigma_min


def dls_velocity(J: np.ndarray, v: np.ndarray, qdot_a: np.ndarray, k_bar: float, sigma_bar: float,
                 null_projector: str = "exact") -> tuple[np.ndarray, float, float]:
    """Eq. (6) with eq. (7) as a plain function (what :meth:`CLIK.step` solves, without the PI and the bounds).

    Args:
        J: 3×n hand Jacobian (m/rad).
        v: Cartesian velocity command [3] (m/s).
        qdot_a: joint velocity [n] (rad/s) to project into the null space of J.
        k_bar, sigma_bar: eq. (7) parameters k̄ (m²/rad²) and σ̄ (m/rad).
        null_projector: ``exact`` (onto ker J) or ``damped`` (the paper's I − J_DLS J).

    Returns:
        (qdot* [n] rad/s, a new array; k² m²/rad²; σ_min m/rad).
    """
    if null_projector not in NULL_PROJECTORS:
        raise ValueError(f"null_projector must be one of {NULL_PROJECTORS}, not {null_projector!r}")
    J = np.asarray(J, dtype=float)
    out = np.zeros(J.shape[1])
    k2, smin = _dls_solve(J, np.asarray(v, dtype=float), np.asarray(qdot_a, dtype=float), k_bar, sigma_bar,
                          null_projector == "exact", out)
    return out, k2, smin


def limit_avoidance_weights(q_min: np.ndarray, q_max: np.ndarray) -> np.ndarray:
    """Per-joint weights s_i = (Δ̄/Δ_i)² of Liégeois' w(q), Δ_i = q_max,i − q_min,i (rad, Δ̄ their mean) [n].

    qdot_a = −gain·s ⊙ (q − q̄) = gain·n·Δ̄²·∇w(q): the gradient of w scaled so that ``gain`` is in 1/s and a
    joint of average range is pulled toward mid-range at rate ``gain``; narrower joints are pulled harder.
    """
    lo = np.asarray(q_min, dtype=float)
    hi = np.asarray(q_max, dtype=float)
    if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
        raise ValueError("joint limits must be n finite ranges with q_min < q_max (rad)")
    span = hi - lo
    if not np.all(np.isfinite(span)) or not np.all(span > 0):
        raise ValueError("joint limits must be n finite ranges with q_min < q_max (rad)")
    return (span.mean() / span) ** 2


def limit_avoidance_velocity(q: np.ndarray, q_min: np.ndarray, q_max: np.ndarray, gain: float) -> np.ndarray:
    """qdot_a [n] (rad/s): gradient ascent on Liégeois' joint-range distance w(q), see limit_avoidance_weights."""
    q_mid = 0.5 * (np.asarray(q_min, dtype=float) + np.asarray(q_max, dtype=float))
    return -gain * limit_avoidance_weights(q_min, q_max) * (np.asarray(q, dtype=float) - q_mid)


def _worst_violation(qdot: np.ndarray, lo: np.ndarray, hi: np.ndarray, held: np.ndarray) -> int:
    """The free joint whose solution overshoots its interval by the largest factor, -1 if none does (NaN: none).

    The factor is qdot_i / bound_i; a bound of 0 (or of the wrong sign) toward the motion counts as infinite. Ties
    go to the lowest index.
    """
    outside = (qdot > hi) | (qdot < lo)
    outside &= ~held
    if not outside.any():
        return -1
    worst, worst_ratio = -1, -math.inf
    for i in np.nonzero(outside)[0].tolist():
        c = float(qdot[i])
        bound = float(hi[i] if c > hi[i] else lo[i])
        ratio = c / bound if (bound > 0.0 if c > hi[i] else bound < 0.0) else math.inf
        if ratio > worst_ratio:
            worst, worst_ratio = i, ratio
    return worst


class CLIK:
    """The CLIK controller of paper section IV with its PI state (one instance per arm; not thread-safe).

    Built and validated once (gains, limits); per call it only computes. Per tick::

        bounds = safety.bounds(q, dt_hold)
        qdot = clik.step(x_ref, xd_ref, x, J, q, dt, saturated, bounds)
        res = safety.apply(q, qdot, dt_hold)
        saturated = res.saturated

    ``saturated`` from the previous tick holds the integral (anti-windup), ``bounds`` lets the other joints take
    over from one stopped by its limit. The returned array is this object's buffer, overwritten by the next
    call: copy it to keep it.

    Telemetry after each step: ``last_k2`` (m²/rad²), ``last_sigma_min`` (m/rad), ``last_error_norm`` (m),
    ``last_held`` (per joint, held at its bound [n] bool; this object's buffer), ``integral`` (m·s, a copy).
    """

    def __init__(self, cfg: CLIKConfig, q_min: Sequence[float] | np.ndarray,
                 q_max: Sequence[float] | np.ndarray) -> None:
        """Build from the CLIK configuration and the joint limits (rad, model convention, n each)."""
        if cfg.null_projector not in NULL_PROJECTORS:
            raise ValueError(f"clik.null_projector must be one of {NULL_PROJECTORS}, not {cfg.null_projector!r}")
        for name in ("k_bar", "sigma_bar", "ke", "tau_e", "integral_limit_m", "integral_zone_m"):
            if not getattr(cfg, name) > 0:
                raise ValueError(f"clik.{name} must be > 0")
        if not cfg.null_gain >= 0:
            raise ValueError("clik.null_gain must be >= 0")
        weights = limit_avoidance_weights(q_min, q_max)
        lo, hi = check_joint_limits(q_min, q_max)
        n = lo.shape[0]
        self.cfg = cfg
        self.n_joints = n
        self._kp = cfg.ke * cfg.tau_e  # proportional gain K_p = K_e·τ_e (1/s)
        self._ki = cfg.ke  # integral gain K_i = K_e (1/s²)
        self._exact_null = cfg.null_projector == "exact"
        self._q_mid = 0.5 * (lo + hi)  # q̄ (rad)
        self._neg_null_w = -cfg.null_gain * weights  # −gain·s_i (1/s): qdot_a = −gain·s ⊙ (q − q̄)
        # per-tick buffers
        self._e = np.zeros(TASK_DIM)  # e = x* − x (m)
        self._v = np.zeros(TASK_DIM)  # v of eq. (10) (m/s)
        self._z = np.zeros(TASK_DIM)  # ∫e dt (m·s)
        self._tmp = np.zeros(TASK_DIM)
        self._qa = np.zeros(n)  # qdot_a (rad/s)
        self._qdot = np.zeros(n)  # the command (rad/s), returned by step
        self.last_held = np.zeros(n, dtype=bool)
        self.last_k2 = 0.0
        self.last_sigma_min = 0.0
        self.last_error_norm = 0.0

    def reset(self) -> None:
        """Forget the integral (e.g. when the reference is re-synchronised to the hand)."""
        self._z.fill(0.0)

    @property
    def integral(self) -> np.ndarray:
        """The regulator's ∫e dt [3] (m·s), a copy."""
        return self._z.copy()

    def step(self, x_ref: np.ndarray, xd_ref: np.ndarray, x: np.ndarray, J: np.ndarray, q: np.ndarray,
             dt: float, saturated: bool = False,
             bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """One CLIK tick: joint-velocity command qdot* [n] (rad/s), this object's buffer.

        Args:
            x_ref: Cartesian reference x* [3] (m).
            xd_ref: its velocity x*dot [3] (m/s), the feed-forward term.
            x: measured hand position [3] (m).
            J: hand Jacobian at q, 3×n (m/rad).
            q: measured joint angles [n] (rad), for the null-space term.
            dt: loop period (s), the integration step of ∫e dt.
            saturated: the safety layer saturated or clamped the previous command: hold the integral.
            bounds: optional per-joint velocity intervals (lo [n], hi [n], rad/s), ``SafetyLayer.bounds(q, dt)``.
                A joint whose solution leaves its interval is held at the bound and eq. (6) is solved again for
                the others with the rest of v (its Jacobian column removed, null-space motion only among the
                free joints), one joint at a time, up to n − 1 joints, so that a joint stopped by its limit does
                not also stop the hand: with an unreachable reference the arm settles where the remaining joints
                cannot reduce the error (the nearest reachable point).

        Shapes are not checked per call. Non-finite inputs give a non-finite command (the safety layer turns it
        into a zero command and a fault), never an exception; the integral only ever absorbs finite errors.
        """
        e = np.subtract(x_ref, x, out=self._e)
        v = np.multiply(e, self._kp, out=self._v)
        v += xd_ref
        v += np.multiply(self._z, self._ki, out=self._tmp)
        qa = np.subtract(q, self._q_mid, out=self._qa)
        qa *= self._neg_null_w
        out = self._qdot
        held = self.last_held
        held.fill(False)
        self.last_k2, self.last_sigma_min = _dls_solve(J, v, qa, self.cfg.k_bar, self.cfg.sigma_bar,
                                                       self._exact_null, out)
        if bounds is not None:
            self._hold_at_bounds(J, v, qa, np.asarray(bounds[0], dtype=float), np.asarray(bounds[1], dtype=float))
        err2 = float(e @ e)
        self.last_error_norm = math.sqrt(err2)
        if not saturated and 0.0 < dt < math.inf and err2 < self.cfg.integral_zone_m**2:  # NaN fails these
            z = self._z
            z += np.multiply(e, dt, out=self._tmp)
            lim = self.cfg.integral_limit_m
            np.minimum(z, lim, out=z)  # each component within ±lim
            np.maximum(z, -lim, out=z)
        return out

    def _hold_at_bounds(self, J: np.ndarray, v: np.ndarray, qa: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Hold the joints whose solution leaves [lo, hi] at their bound, one at a time, and re-solve the rest."""
        out = self._qdot
        held = self.last_held
        for _ in range(self.n_joints - 1):  # at least one joint is left to solve for
            i = _worst_violation(out, lo, hi, held)
            if i < 0:
                return
            held[i] = True
            out[i] = min(max(out[i], lo[i]), hi[i])  # at its bound; joints held before keep their value
            free = ~held
            rest = v - J[:, held] @ out[held]  # what the free joints must still realise (m/s)
            solution = np.zeros(int(np.count_nonzero(free)))
            self.last_k2, self.last_sigma_min = _dls_solve(J[:, free], rest, qa[free], self.cfg.k_bar,
                                                           self.cfg.sigma_bar, self._exact_null, solution)
            out[free] = solution
