"""The online receding-horizon reference generator: x*, ẋ* driven toward the target by u_t = μ_0(ξ_t).

Every planner step (dt of the weights file) the RH law evaluates the first stage network on
ξ = [target − x*, ẋ_target − ẋ*] (paper order ``[dx, dvx, dy, dvy, dz, dvz]``; the target's velocity from the
controller's target tracker, 0 for a still target) and holds the
Cartesian acceleration u (m/s²) for dt. The reference (x*, ẋ*) is integrated exactly at every loop tick under that
zero-order hold, so a loop period that divides dt reproduces the trained discrete dynamics exactly and one weights
file serves every such period.

A new target (``step(..., new_target=True)``: a jump, not the next sample of a moving target's path) is planned
on at the tick it arrives instead of at the next planner step: μ0 is evaluated then and the planner-step grid
restarts there. The hold it interrupts lasted a whole number of ticks, less than dt; every hold after it lasts
exactly dt again and starts from an exact state of the reference, so from the new target on the reference is a
trajectory of the trained discrete dynamics (x⁺ = x + dt ẋ + dt²/2 u, ẋ⁺ = ẋ + dt u) — only the grid's phase
moved. The decision depends on the inputs only, so a replay reproduces it.

Anti wind-up: the reference starts from the measured hand on activation (:meth:`ReferencePlanner.reset`) and is
re-synced to it whenever the measured hand is farther than ``resync_m`` from the reference (arm blocked, at a
joint limit, saturated), so the reference never runs away from the arm. Inputs outside the trained domain (a
target beyond the workspace) are clipped to the sampling box ``±in_scale``, and an acceleration component that
would push the reference speed beyond the trained velocity range is zeroed (speed cap: |ẋ*_j| <= vel_range +
U·dt), so the hand heads for a far target at a trained speed, gets as near as it can and stays still there.
A non-finite target is ignored (the last valid one is kept, or the reference holds still if there was none) and
counted.
"""

from __future__ import annotations

import math

import numpy as np

from jamesd.planner.network import Network, ticks_per_step
from jamesd.planner.problem import NU, NX, POS, VEL


class ReferencePlanner:
    """Receding-horizon Cartesian reference for one hand (SI units: m, m/s, m/s², s).

    Built and validated once (weights, period); per tick only computes, into preallocated arrays.

    Args:
        net: validated weights (:func:`jamesd.planner.network.load`).
        period_s: control-loop period (s); must divide ``net.dt`` (WeightsError otherwise).
        resync_m: re-sync distance between measured hand and reference (m), e.g.
            ``config.PlannerConfig.resync_distance_m``.

    State (arrays [3], this object's buffers, updated in place by :meth:`step` and :meth:`reset`): ``x_ref``
    (x*, m), ``xd_ref`` (ẋ*, m/s), ``u`` (the held acceleration, m/s²); ``active`` (bool).

    Counters (ints, for the status line): ``planner_steps`` (μ_0 evaluations), ``resyncs``, ``bad_targets``
    (non-finite targets ignored), ``clipped`` (planner steps whose ξ left the trained box), ``speed_capped``
    (control components zeroed by the speed cap), ``replans`` (planner steps restarted early on a new target).
    """

    def __init__(self, net: Network, period_s: float, resync_m: float) -> None:
        if not (math.isfinite(resync_m) and resync_m > 0.0):
            raise ValueError(f"resync_m must be a positive distance in metres, not {resync_m!r}")
        self.ticks_per_step = ticks_per_step(net.dt, period_s)  # validates the period
        self.period_s = float(period_s)
        self.dt = float(net.dt)
        self.resync_m = float(resync_m)
        self._mu0 = net.mu0()
        self._box = np.array(net.in_scale, dtype=float)  # the trained box ±in_scale of ξ (m, m/s)
        self._vcap = float(np.min(net.in_scale[VEL]))  # trained velocity range (m/s)
        self.x_ref = np.zeros(NU)  # x* (m)
        self.xd_ref = np.zeros(NU)  # ẋ* (m/s)
        self.u = np.zeros(NU)  # held acceleration (m/s²)
        self._xi = np.zeros(NX)  # μ_0's input ξ (m, m/s)
        if not (np.array_equal(POS, (0, 2, 4)) and np.array_equal(VEL, (1, 3, 5))):
            raise ValueError(f"ξ order must be [dx, dvx, dy, dvy, dz, dvz] (POS {POS}, VEL {VEL})")
        self._xi_pos = self._xi[0::2]  # views of ξ: the position errors (m) and the velocity errors (m/s)
        self._xi_vel = self._xi[1::2]
        self._d = np.zeros(NU)  # x_meas − x* (m)
        self._tmp = np.zeros(NU)
        self._target = np.zeros(NU)  # last valid target (m)
        self._has_target = False
        self._target_vel = np.zeros(NU)  # the target's velocity (m/s; 0: still)
        self._tick = 0  # ticks since the last μ_0 evaluation
        self.active = False
        self.planner_steps = 0
        self.resyncs = 0
        self.bad_targets = 0
        self.clipped = 0
        self.speed_capped = 0
        self.replans = 0

    def reset(self, x: np.ndarray, xd: np.ndarray | None = None) -> None:
        """Start (or restart) the reference at the measured hand position x [3] (m) and velocity xd [3] (m/s,
        default 0)."""
        self.x_ref[:] = x
        if xd is None:
            self.xd_ref.fill(0.0)
        else:
            self.xd_ref[:] = xd
        self.u.fill(0.0)
        self._tick = 0
        self.active = True

    def deactivate(self) -> None:
        """Stop planning; the next :meth:`step` re-activates from the measured hand."""
        self.active = False

    def step(self, target: np.ndarray, x_meas: np.ndarray, target_velocity: np.ndarray | None = None, *,
             new_target: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """One loop tick: returns (x* [3] m, ẋ* [3] m/s) at the end of this tick (``x_ref``, ``xd_ref``).

        ``target`` [3] (m) is the newest target position, ``x_meas`` [3] (m) the measured hand,
        ``target_velocity`` [3] (m/s) the target's velocity (None: still): ξ's velocity part is then the target's
        velocity minus ẋ*, the paper's ξ for a moving target (Remark 1). ``new_target``: this tick's target is a
        new one (a jump, not the next sample of a moving target's path): μ0 is evaluated on it at this tick, and
        the planner step restarts there (see :meth:`_plan`), instead of waiting up to one planner step. The
        returned arrays are this object's buffers, overwritten next tick; ``u`` holds the acceleration of this
        tick.
        """
        if not self.active:
            self.reset(x_meas)
        d = np.subtract(x_meas, self.x_ref, out=self._d)
        if float(d @ d) > self.resync_m**2:
            self.reset(x_meas)
            self.resyncs += 1
        if np.isfinite(target).all():
            self._target[:] = target
            self._has_target = True
            if new_target and self._tick != 0:  # a new target: plan on it now, a fresh planner step from here
                self._tick = 0
                self.replans += 1
        else:
            self.bad_targets += 1
        if target_velocity is not None and np.isfinite(target_velocity).all():
            self._target_vel[:] = target_velocity
        else:
            self._target_vel.fill(0.0)
        if self._tick == 0:
            self._plan()
        # Exact zero-order-hold integration over one tick h: x* += h ẋ* + h²/2 u, ẋ* += h u.
        h = self.period_s
        self.x_ref += np.multiply(self.xd_ref, h, out=self._tmp)
        self.x_ref += np.multiply(self.u, 0.5 * h * h, out=self._tmp)
        self.xd_ref += np.multiply(self.u, h, out=self._tmp)
        self._tick += 1
        if self._tick >= self.ticks_per_step:
            self._tick = 0
        return self.x_ref, self.xd_ref

    def _plan(self) -> None:
        """One planner step: u = μ_0(ξ), ξ = [target − x*, ẋ_target − ẋ*] clipped to the trained box, then the
        speed cap."""
        xi = self._xi
        if self._has_target:
            np.subtract(self._target, self.x_ref, out=self._xi_pos)
        else:  # no valid target yet: hold still where the reference is
            self._xi_pos.fill(0.0)
        np.subtract(self._target_vel, self.xd_ref, out=self._xi_vel)
        if (np.abs(xi) > self._box).any():  # outside the trained box (NaN compares False): clip to it
            np.clip(xi, -self._box, self._box, out=xi)
            self.clipped += 1
        self.u[:] = self._mu0(xi)
        # speed cap: never accelerate beyond the trained velocity range
        v = self.xd_ref
        capped = ((v >= self._vcap) & (self.u > 0.0)) | ((v <= -self._vcap) & (self.u < 0.0))
        if capped.any():
            self.u[capped] = 0.0
            self.speed_capped += int(np.count_nonzero(capped))
        self.planner_steps += 1
