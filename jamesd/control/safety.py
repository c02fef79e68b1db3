"""The last layer before the wire: joint-velocity saturation, joint-limit clamp, non-finite input policy.

Pure core: :func:`limit_command` maps (q [rad], commanded qdot [rad/s], dt [s], limits [rad], qd_max [rad/s],
margin [rad]) to a safe command, for any number of joints n (the length of the limits). :class:`SafetyLayer`
holds the limits from the configuration, a preallocated :class:`SafetyResult` and counters for telemetry. All in
SI, model joint convention.

Per joint i the allowed velocity interval [lo_i, hi_i] always contains 0 (:func:`velocity_bounds`):

* toward a limit at distance d > 0 the limit allows min(qd_max/margin, 1/dt)·d: the speed ramps down linearly
  inside the margin (the distance then decays exponentially, rate qd_max/margin) and a single step never
  crosses the limit;
* a joint at or outside a limit may not move further out (allowed 0) but may move back inward;
* inward motion is limited by the speed saturation only.

The command is first clamped per joint to [lo_i, hi_i] (a limit is a per-joint constraint: only that joint
stops, the others keep moving), then the whole vector is scaled uniformly so that max_i |qdot_i| ≤ qd_max
(scaling keeps the direction of the joint velocity and so, to first order, the Cartesian direction J·qdot of the
hand; per-joint clipping would bend the hand path). Since every interval contains 0, scaling keeps the limits.

Non-finite q, command or dt (or dt ≤ 0), or a vector of the wrong length, gives a zero command and a fault name,
never an exception.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from jamesd.config import SafetyConfig

FAULT_Q = "nonfinite_q"  # a joint angle is NaN/inf (or q has the wrong length)
FAULT_COMMAND = "nonfinite_command"  # a commanded joint velocity is NaN/inf (or the command has the wrong length)
FAULT_DT = "bad_dt"  # the period is NaN/inf or not > 0

# The one-step bound d/dt is shrunk by this relative amount so that q + qdot·dt, rounded, stays inside.
_STEP_SHRINK = 1.0 - 1e-12


@dataclass
class SafetyResult:
    """The safe command of one tick (reused from tick to tick by :class:`SafetyLayer`).

    Attributes:
        qdot: safe joint velocities [n] (rad/s).
        limited: per joint, True when it was clamped by its joint limit (or margin) [n] (bool).
        saturated: the command was changed (uniformly scaled, limit-clamped or zeroed by a fault).
        scale: the uniform speed-scaling factor applied after the limit clamp (1.0 = none; 0.0 on a fault).
        fault: ``None``, or the name of the fault that zeroed the command (FAULT_Q, FAULT_COMMAND, FAULT_DT).
    """

    qdot: np.ndarray
    limited: np.ndarray
    saturated: bool = False
    scale: float = 1.0
    fault: str | None = None

    @classmethod
    def zeros(cls, n_joints: int) -> SafetyResult:
        """A result for ``n_joints`` joints: zero command, nothing limited."""
        return cls(np.zeros(n_joints), np.zeros(n_joints, dtype=bool))

    def limited_joints(self) -> tuple[int, ...]:
        """The indices of the joints clamped by a limit."""
        return tuple(int(i) for i in np.flatnonzero(self.limited))


def check_joint_limits(q_min: Sequence[float] | np.ndarray, q_max: Sequence[float] | np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The joint limits (rad) as two new read-only float arrays [n]; ValueError unless they are n ≥ 1 finite angles
    each with q_min < q_max for every joint."""
    lo = np.array(q_min, dtype=float)
    hi = np.array(q_max, dtype=float)
    if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
        raise ValueError(f"joint limits must be two vectors of n finite angles (rad), got shapes {lo.shape} and "
                         f"{hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("joint limits must be n finite angles each (rad)")
    if not np.all(lo < hi):
        raise ValueError("joint limits: q_min must be below q_max for every joint (q_min < q_max)")
    lo.flags.writeable = False
    hi.flags.writeable = False
    return lo, hi


def _outward_rate(dt: float, ramp: float) -> float:
    """Outward speed allowed per rad of distance to a limit (1/s): min(qd_max/margin, (1 − 1e-12)/dt)."""
    return min(ramp, _STEP_SHRINK / dt)


def _bounds_into(q: np.ndarray, dt: float, q_min: np.ndarray, q_max: np.ndarray, ramp: float,
                 lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The per-joint velocity intervals (rad/s) written into ``lo``, ``hi``; see :func:`velocity_bounds`."""
    if not 0.0 < dt < math.inf:
        lo.fill(0.0)
        hi.fill(0.0)
        return lo, hi
    rate = _outward_rate(dt, ramp)
    # distance to each limit, 0 at or beyond it (fmax also turns a NaN distance into 0: no motion allowed)
    np.subtract(q_max, q, out=hi)
    np.fmax(hi, 0.0, out=hi)
    hi *= rate
    np.subtract(q, q_min, out=lo)
    np.fmax(lo, 0.0, out=lo)
    lo *= -rate
    return lo, hi


def velocity_bounds(q: Sequence[float] | np.ndarray, dt: float, q_min: Sequence[float] | np.ndarray,
                    q_max: Sequence[float] | np.ndarray, qd_max: float, margin: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint velocity intervals the joint limits allow: (lo [n], hi [n]) rad/s, lo_i ≤ 0 ≤ hi_i (new arrays).

    :func:`limit_command` clamps each joint to its interval and then scales the whole vector to qd_max. The
    CLIK takes the same intervals (``CLIK.step(..., bounds=)``) to re-solve for the other joints when one is
    stopped by its limit. A non-finite q_i gives [0, 0]; a bad dt gives [0, 0] for every joint.
    """
    n = len(q_min)
    ramp = qd_max / margin if margin > 0.0 else math.inf
    return _bounds_into(np.asarray(q, dtype=float), dt, np.asarray(q_min, dtype=float),
                        np.asarray(q_max, dtype=float), ramp, np.zeros(n), np.zeros(n))


def _fault(out: SafetyResult, name: str) -> SafetyResult:
    out.qdot.fill(0.0)
    out.limited.fill(False)
    out.saturated = True
    out.scale = 0.0
    out.fault = name
    return out


def _limit(q: np.ndarray, cmd: np.ndarray, dt: float, q_min: np.ndarray, q_max: np.ndarray, qd_max: float,
           ramp: float, out: SafetyResult, lo: np.ndarray, hi: np.ndarray) -> SafetyResult:
    """limit_command on float arrays, ramp = qd_max/margin (1/s); ``lo``, ``hi`` are work buffers [n]."""
    n = q_min.shape[0]
    if q.shape != (n,) or not np.isfinite(q).all():
        return _fault(out, FAULT_Q)
    if cmd.shape != (n,) or not np.isfinite(cmd).all():
        return _fault(out, FAULT_COMMAND)
    if not 0.0 < dt < math.inf:
        return _fault(out, FAULT_DT)
    _bounds_into(q, dt, q_min, q_max, ramp, lo, hi)
    qdot = out.qdot
    np.minimum(cmd, hi, out=qdot)  # per-joint clamp to [lo_i, hi_i]
    np.maximum(qdot, lo, out=qdot)
    np.not_equal(qdot, cmd, out=out.limited)
    peak = float(np.abs(qdot).max())
    if peak > qd_max:  # then one uniform scale to qd_max
        out.scale = qd_max / peak
        qdot *= out.scale
        out.saturated = True
    else:
        out.scale = 1.0
        out.saturated = bool(out.limited.any())
    out.fault = None
    return out


def limit_command(q: Sequence[float] | np.ndarray, qdot_cmd: Sequence[float] | np.ndarray, dt: float,
                  q_min: Sequence[float] | np.ndarray, q_max: Sequence[float] | np.ndarray, qd_max: float,
                  margin: float, out: SafetyResult | None = None) -> SafetyResult:
    """The safe joint-velocity command for the next ``dt`` seconds (pure; writes into ``out`` if given).

    Args:
        q: measured joint angles [n] (rad).
        qdot_cmd: commanded joint velocities [n] (rad/s).
        dt: how long the command is held (s): the loop period, or the position look-ahead if that is longer.
        q_min, q_max: joint limits [n] (rad), finite, q_min < q_max; n is their length.
        qd_max: joint-speed saturation (rad/s), > 0.
        margin: deceleration margin inside each limit (rad), ≥ 0.
        out: result object for n joints to fill (avoids allocation); a new one when ``None``.

    Returns:
        ``out``: every |qdot_i| ≤ qd_max, q_i + qdot_i·dt within [q_min,i, q_max,i] for joints inside their
        range (to rounding), and for joints outside their range qdot_i only points back inward.
    """
    lo_lim = np.asarray(q_min, dtype=float)
    hi_lim = np.asarray(q_max, dtype=float)
    n = lo_lim.shape[0]
    if out is None:
        out = SafetyResult.zeros(n)
    elif out.qdot.shape != (n,) or out.limited.shape != (n,):
        raise ValueError(f"limit_command: out holds {out.qdot.shape} joints, the limits {n}")
    ramp = qd_max / margin if margin > 0.0 else math.inf  # outward speed allowed per rad of distance (1/s)
    return _limit(np.asarray(q, dtype=float), np.asarray(qdot_cmd, dtype=float), dt, lo_lim, hi_lim, qd_max, ramp,
                  out, np.zeros(n), np.zeros(n))


class SafetyLayer:
    """:func:`limit_command` with the configured limits, one preallocated result and telemetry counters.

    Built and validated once (limits, speed, margin); per call it only computes, for n joints (n = the length of
    the limits).

    Attributes:
        q_min, q_max: joint limits [n] (rad), model convention, read-only arrays.
        n_joints: n.
        qd_max: joint-speed saturation (rad/s) = min(qd_max_deg_s, qd_limit_deg_s) converted once.
        margin: deceleration margin (rad).
        result: the :class:`SafetyResult` every :meth:`apply` fills and returns.
        n_calls, n_saturated, n_limited, n_faults: counts since construction.
        last_fault: the most recent fault name (sticky until ``clear_fault``).
    """

    def __init__(self, cfg: SafetyConfig, q_min: Sequence[float] | np.ndarray,
                 q_max: Sequence[float] | np.ndarray) -> None:
        """Build from the safety configuration and the joint limits (rad, n each, q_min < q_max)."""
        self.q_min, self.q_max = check_joint_limits(q_min, q_max)
        self.n_joints = int(self.q_min.shape[0])
        if not 0.0 < cfg.qd_max_deg_s <= cfg.qd_limit_deg_s:
            raise ValueError(f"safety.qd_max_deg_s must be in (0, {cfg.qd_limit_deg_s}], not {cfg.qd_max_deg_s}")
        if not cfg.limit_margin_deg >= 0.0:
            raise ValueError("safety.limit_margin_deg must be >= 0")
        self.qd_max = math.radians(min(cfg.qd_max_deg_s, cfg.qd_limit_deg_s))
        self.margin = math.radians(cfg.limit_margin_deg)
        self._ramp = self.qd_max / self.margin if self.margin > 0.0 else math.inf  # 1/s
        n = self.n_joints
        self.result = SafetyResult.zeros(n)
        self._lo = np.zeros(n)  # bounds() output
        self._hi = np.zeros(n)
        self._work_lo = np.zeros(n)  # apply()'s intervals
        self._work_hi = np.zeros(n)
        self.n_calls = 0
        self.n_saturated = 0
        self.n_limited = 0
        self.n_faults = 0
        self.last_fault: str | None = None

    def apply(self, q: np.ndarray, qdot_cmd: np.ndarray, dt: float) -> SafetyResult:
        """The safe command for this tick: q [n] (rad), qdot_cmd [n] (rad/s), held dt (s).

        Returns :attr:`result`, overwritten by the next call.
        """
        r = _limit(q, qdot_cmd, dt, self.q_min, self.q_max, self.qd_max, self._ramp, self.result, self._work_lo,
                   self._work_hi)
        self.n_calls += 1
        if r.fault is not None:
            self.n_faults += 1
            self.last_fault = r.fault
        elif r.saturated:
            self.n_saturated += 1
            if r.limited.any():
                self.n_limited += 1
        return r

    def bounds(self, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """:func:`velocity_bounds` at q [n] (rad) for a command held dt (s): (lo [n], hi [n]) rad/s.

        The two arrays are this object's, overwritten by the next call.
        """
        return _bounds_into(q, dt, self.q_min, self.q_max, self._ramp, self._lo, self._hi)

    def clear_fault(self) -> None:
        """Forget the sticky ``last_fault`` (counters are kept)."""
        self.last_fault = None
