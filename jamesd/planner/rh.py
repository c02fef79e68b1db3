"""The online receding-horizon reference generator: x*, ẋ* driven toward the target by u_t = μ_0(ξ_t).

Every planner step (dt of the weights file) the RH law evaluates the first stage network on
ξ = [target − x*, 0 − ẋ*] (paper order ``[dx, dvx, dy, dvy, dz, dvz]``, the target assumed still) and holds the
Cartesian acceleration u (m/s²) for dt. The reference (x*, ẋ*) is integrated exactly at every loop tick under that
zero-order hold, so a loop period that divides dt reproduces the trained discrete dynamics exactly and one weights
file serves every such period.

Anti wind-up: the reference starts from the measured hand on activation (:meth:`ReferencePlanner.reset`) and is
re-synced to it whenever the measured hand is farther than ``resync_m`` from the reference (arm blocked, at a
joint limit, saturated), so the reference never runs away from the arm. Inputs outside the trained domain (a
target beyond the workspace) are clipped to the sampling box ``±in_scale``, and an acceleration component that
would push the reference speed beyond the trained velocity range is zeroed (speed cap: |ẋ*_j| <= vel_range +
U·dt), so the hand heads for a far target at a trained speed, gets as near as it can and stays still there.
A non-finite target is ignored (the last valid one is kept, or the reference holds still if there was none) and
counted.

Hot path: :meth:`ReferencePlanner.step_floats` works on Python floats (on 3-vectors a numpy call costs more than the
arithmetic) and returns tuples; :meth:`ReferencePlanner.step` is the same tick returning its internal arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from jamesd.planner.network import Mu0, Network, ticks_per_step
from jamesd.planner.problem import NU, NX, POS, VEL


class ReferencePlanner:
    """Receding-horizon Cartesian reference for one hand (SI units: m, m/s, m/s², s).

    Args:
        net: validated weights (:func:`jamesd.planner.network.load`).
        period_s: control-loop period (s); must divide ``net.dt`` (WeightsError otherwise).
        resync_m: re-sync distance between measured hand and reference (m), e.g.
            ``config.PlannerConfig.resync_distance_m``.

    State: ``x_star``, ``xd_star`` (tuples of 3 floats, m and m/s: the reference itself, replaced each step) and
    ``x_ref``, ``xd_ref``, ``u`` (arrays [3]: x*, ẋ* and the held acceleration as of the last :meth:`step` or
    :meth:`reset`; :meth:`step_floats`, the same tick without them, leaves them alone).

    Counters (ints, for the status line): ``planner_steps`` (μ_0 evaluations), ``resyncs``, ``bad_targets``
    (non-finite targets ignored), ``clipped`` (planner steps whose ξ left the trained box), ``speed_capped``
    (control components zeroed by the speed cap).
    """

    def __init__(self, net: Network, period_s: float, resync_m: float) -> None:
        if not (math.isfinite(resync_m) and resync_m > 0.0):
            raise ValueError(f"resync_m must be a positive distance in metres, not {resync_m!r}")
        self.ticks_per_step = ticks_per_step(net.dt, period_s)  # validates the period
        self.period_s = float(period_s)
        self.dt = float(net.dt)
        self.resync_m = float(resync_m)
        self._resync2 = self.resync_m ** 2
        self._mu0: Mu0 = net.mu0()
        self._mu0_eval = self._mu0.evaluate  # μ_0 of the state in the network's input buffer, (u_x, u_y, u_z)
        self._xi = self._mu0.xi[:NX]  # the network's input buffer (ξ), written in place
        self._xi_mv = memoryview(self._xi)  # item writes through a memoryview skip numpy's indexing machinery
        if not (np.array_equal(POS, (0, 2, 4)) and np.array_equal(VEL, (1, 3, 5))):
            raise ValueError(f"ξ order must be [dx, dvx, dy, dvy, dz, dvz] (POS {POS}, VEL {VEL})")
        self._in_scale = tuple(float(v) for v in net.in_scale)  # the trained box ±in_scale of ξ (m, m/s)
        self._vcap = float(np.min(net.in_scale[VEL]))  # trained velocity range (m/s)
        # The state lives in Python floats (scalar math beats numpy on 3-vectors): x_star, xd_star (tuples, read
        # them, never assign); x_ref, xd_ref, u are array views of one buffer that step() writes from it.
        self.x_star = (0.0, 0.0, 0.0)  # x* (m)
        self.xd_star = (0.0, 0.0, 0.0)  # ẋ* (m/s)
        self._u = (0.0, 0.0, 0.0)  # held acceleration (m/s²)
        self._out = np.zeros(3 * NU)  # [x*, ẋ*, u], written once per step
        self.x_ref = self._out[0:NU]  # x* (m)
        self.xd_ref = self._out[NU:2 * NU]  # ẋ* (m/s)
        self.u = self._out[2 * NU:]  # held acceleration (m/s²)
        self._target: tuple[float, ...] | None = None  # last valid target (m)
        self._has_target = False
        self._h = self.period_s
        self._half_h2 = 0.5 * self.period_s ** 2
        self._tick = 0  # ticks since the last μ_0 evaluation
        self.active = False
        self.planner_steps = 0
        self.resyncs = 0
        self.bad_targets = 0
        self.clipped = 0
        self.speed_capped = 0

    def reset(self, x_meas: np.ndarray | Sequence[float], xd_meas: np.ndarray | Sequence[float] | None = None) -> None:
        """Start (or restart) the reference at the measured hand position (m) and velocity (m/s, default 0)."""
        self.x_ref[:] = x_meas
        if xd_meas is None:
            self.xd_ref.fill(0.0)
        else:
            self.xd_ref[:] = xd_meas
        self.u.fill(0.0)
        self.x_star = tuple(self.x_ref.tolist())
        self.xd_star = tuple(self.xd_ref.tolist())
        self._u = (0.0, 0.0, 0.0)
        self._tick = 0
        self.active = True

    def _clip_to_box(self, xi: list[float]) -> list[float]:
        """ξ clipped to the trained box ±in_scale (NaN stays NaN, as with np.clip); counted in ``clipped``."""
        for j, s in enumerate(self._in_scale):
            if xi[j] > s:
                xi[j] = s
            elif xi[j] < -s:
                xi[j] = -s
        self.clipped += 1
        return xi

    def _speed_cap(self, v: tuple[float, float, float], u: list[float]) -> list[float]:
        """Zero each u_j that would push |ẋ*_j| beyond the trained velocity range; counted in ``speed_capped``."""
        cap = self._vcap
        for j in range(NU):
            if (v[j] >= cap and u[j] > 0.0) or (v[j] <= -cap and u[j] < 0.0):
                u[j] = 0.0
                self.speed_capped += 1
        return u

    def deactivate(self) -> None:
        """Stop planning; the next :meth:`step` re-activates from the measured hand."""
        self.active = False

    def step(self, target: np.ndarray | Sequence[float], x_meas: np.ndarray | Sequence[float],
             xd_meas: np.ndarray | Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One loop tick: returns (x* [3] m, ẋ* [3] m/s, u [3] m/s²) at the end of this tick.

        ``target`` (m) is the newest target position, ``x_meas`` (m) the measured hand (and ``xd_meas`` its
        velocity, used only when re-syncing): float arrays [3] or sequences of 3 Python floats. The returned arrays
        are internal buffers, overwritten next tick.
        """
        (x0, x1, x2), (v0, v1, v2) = self.step_floats(target, x_meas, xd_meas)
        u0, u1, u2 = self._u
        o = self._out  # (numpy item writes: cheaper than a slice assignment, cold or warm)
        o[0], o[1], o[2], o[3], o[4], o[5], o[6], o[7], o[8] = x0, x1, x2, v0, v1, v2, u0, u1, u2
        return self.x_ref, self.xd_ref, self.u

    def step_floats(self, target: np.ndarray | Sequence[float], x_meas: np.ndarray | Sequence[float],
                    xd_meas: np.ndarray | Sequence[float] | None = None) -> tuple[tuple[float, float, float],
                                                                                 tuple[float, float, float]]:
        """:meth:`step` without the arrays (the daemon's hot path): returns (x*, ẋ*) as tuples of floats (m, m/s),
        the new ``x_star``/``xd_star``; ``x_ref``, ``xd_ref`` and ``u`` are left as they were."""
        if not self.active:
            self.reset(x_meas, xd_meas)
        m0, m1, m2 = x_meas.tolist() if isinstance(x_meas, np.ndarray) else x_meas
        x0, x1, x2 = self.x_star
        d0 = m0 - x0
        d1 = m1 - x1
        d2 = m2 - x2
        if d0 * d0 + d1 * d1 + d2 * d2 > self._resync2:
            self.reset(x_meas, xd_meas)
            self.resyncs += 1
            x0, x1, x2 = self.x_star
        v0, v1, v2 = self.xd_star
        if target is not self._target:  # the very tuple kept last tick is already checked (tuples are immutable)
            t = target.tolist() if isinstance(target, np.ndarray) else target
            if math.isfinite(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]):
                self._target = tuple(t)
                self._has_target = True
            else:
                self.bad_targets += 1
        if self._tick == 0:
            if self._has_target:
                t0, t1, t2 = self._target
                p0, p1, p2 = t0 - x0, t1 - x1, t2 - x2
            else:  # no valid target yet: hold still where the reference is
                p0 = p1 = p2 = 0.0
            s0, s1, s2, s3, s4, s5 = self._in_scale
            # ξ = [dx, dvx, dy, dvy, dz, dvz]; outside the trained box (|ξ_j| / in_scale_j > 1, NaN compares False
            # as in numpy) it is clipped to the box
            xi = self._xi_mv
            if (abs(p0) / s0 > 1.0 or abs(v0) / s1 > 1.0 or abs(p1) / s2 > 1.0 or abs(v1) / s3 > 1.0
                    or abs(p2) / s4 > 1.0 or abs(v2) / s5 > 1.0):
                xi[0], xi[1], xi[2], xi[3], xi[4], xi[5] = self._clip_to_box([p0, -v0, p1, -v1, p2, -v2])
            else:
                xi[0], xi[1], xi[2], xi[3], xi[4], xi[5] = p0, -v0, p1, -v1, p2, -v2
            u0, u1, u2 = self._mu0_eval()
            cap = self._vcap  # speed cap: never accelerate beyond the trained velocity range
            if abs(v0) >= cap or abs(v1) >= cap or abs(v2) >= cap:  # at the cap (rare)
                u0, u1, u2 = self._speed_cap((v0, v1, v2), [u0, u1, u2])
            self._u = (u0, u1, u2)
            self.planner_steps += 1
        else:
            u0, u1, u2 = self._u
        # Exact zero-order-hold integration over one tick h: x += h ẋ + h²/2 u, ẋ += h u (the same float
        # operations, in the same order, as the array form x += ẋ·h; x += u·h²/2; ẋ += u·h).
        h = self._h
        c = self._half_h2
        x0 = x0 + v0 * h + u0 * c
        x1 = x1 + v1 * h + u1 * c
        x2 = x2 + v2 * h + u2 * c
        v0 += u0 * h
        v1 += u1 * h
        v2 += u2 * h
        self._tick += 1
        if self._tick >= self.ticks_per_step:
            self._tick = 0
        xs = self.x_star = (x0, x1, x2)
        xds = self.xd_star = (v0, v1, v2)
        return xs, xds
