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

Hot path: :meth:`ReferencePlanner.step` allocates no arrays; it returns its internal buffers.
"""

from __future__ import annotations

import math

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
        self._xi = self._mu0.xi[:NX]  # the network's input buffer (ξ), written in place
        self._xi_pos = self._xi[POS[0]:NX:2]  # views: position errors dx, dy, dz
        self._xi_vel = self._xi[VEL[0]:NX:2]  # velocity errors dvx, dvy, dvz
        self._lo = -np.asarray(net.in_scale, dtype=float)
        self._hi = np.asarray(net.in_scale, dtype=float).copy()
        self._vcap = float(np.min(net.in_scale[VEL]))  # trained velocity range (m/s)
        self.x_ref = np.zeros(NU)  # x* (m)
        self.xd_ref = np.zeros(NU)  # ẋ* (m/s)
        self.u = np.zeros(NU)  # held acceleration (m/s²)
        self._target = np.zeros(NU)  # last valid target (m)
        self._has_target = False
        self._tmp = np.zeros(NU)
        self._z = np.zeros(NX)  # |ξ| / in_scale
        self._h = self.period_s
        self._half_h2 = 0.5 * self.period_s ** 2
        self._tick = 0  # ticks since the last μ_0 evaluation
        self.active = False
        self.planner_steps = 0
        self.resyncs = 0
        self.bad_targets = 0
        self.clipped = 0
        self.speed_capped = 0

    def reset(self, x_meas: np.ndarray, xd_meas: np.ndarray | None = None) -> None:
        """Start (or restart) the reference at the measured hand position (m) and velocity (m/s, default 0)."""
        self.x_ref[:] = x_meas
        if xd_meas is None:
            self.xd_ref.fill(0.0)
        else:
            self.xd_ref[:] = xd_meas
        self.u.fill(0.0)
        self._tick = 0
        self.active = True

    def deactivate(self) -> None:
        """Stop planning; the next :meth:`step` re-activates from the measured hand."""
        self.active = False

    def step(self, target: np.ndarray, x_meas: np.ndarray,
             xd_meas: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One loop tick: returns (x* [3] m, ẋ* [3] m/s, u [3] m/s²) at the end of this tick.

        ``target`` (m) is the newest target position, ``x_meas`` (m) the measured hand (and ``xd_meas`` its
        velocity, used only when re-syncing). The returned arrays are internal buffers, overwritten next tick.
        """
        if not self.active:
            self.reset(x_meas, xd_meas)
        tmp = self._tmp
        np.subtract(x_meas, self.x_ref, out=tmp)
        if float(np.dot(tmp, tmp)) > self._resync2:
            self.reset(x_meas, xd_meas)
            self.resyncs += 1
        if math.isfinite(float(np.dot(target, target))):
            self._target[:] = target
            self._has_target = True
        else:
            self.bad_targets += 1
        if self._tick == 0:
            if self._has_target:
                np.subtract(self._target, self.x_ref, out=self._xi_pos)
                np.negative(self.xd_ref, out=self._xi_vel)
            else:  # no valid target yet: hold still where the reference is
                self._xi_pos.fill(0.0)
                np.negative(self.xd_ref, out=self._xi_vel)
            np.divide(self._xi, self._hi, out=self._z)
            np.abs(self._z, out=self._z)
            if self._z.max() > 1.0:  # outside the trained box: clip to it
                np.clip(self._xi, self._lo, self._hi, out=self._xi)
                self.clipped += 1
            u = self.u
            u[:] = self._mu0.evaluate()
            xd, cap = self.xd_ref, self._vcap
            for j in range(NU):  # speed cap: never accelerate beyond the trained velocity range
                if (xd[j] >= cap and u[j] > 0.0) or (xd[j] <= -cap and u[j] < 0.0):
                    u[j] = 0.0
                    self.speed_capped += 1
            self.planner_steps += 1
        # Exact zero-order-hold integration over one tick h: x += h ẋ + h²/2 u, ẋ += h u.
        np.multiply(self.xd_ref, self._h, out=tmp)
        self.x_ref += tmp
        np.multiply(self.u, self._half_h2, out=tmp)
        self.x_ref += tmp
        np.multiply(self.u, self._h, out=tmp)
        self.xd_ref += tmp
        self._tick += 1
        if self._tick >= self.ticks_per_step:
            self._tick = 0
        return self.x_ref, self.xd_ref, self.u
