"""The control core as one object: ``Controller.update(TickInput) -> TickOutput``, once per loop tick.

One tick, in one direction (docs/architecture.md)::

    q, qd ──> kinematics: hand x, Jacobian J
    target samples ──> target tracker: the target's position and velocity now (jamesd.planner.target)
    plan, by ``planner.kind``:
      cartesian: target, x ──> reference x*, x*dot (receding-horizon law u = μ0(ξ), ZOH)
                 x*, x*dot, x, J, q ──> CLIK with the safety layer's per-joint velocity intervals ──> qdot*
      joint:     q, target ──> qdot* (the joint-space network of Remark 4); x*, x*dot its forward kinematics
      ik:        target ──> goal posture (minimax IK) ──> straight joint move at the speed bound ──> qdot*;
                 x*, x*dot the forward kinematics of the planned joint motion
    q, qdot* ──> safety: limit clamp, ±qd_max saturation ──> safe qdot
    safe qdot ──> joint reference q_ref (integrated, kept near the measured q) ──> JointCommand for the plant
    target, q ──> reachability: does any posture inside the joint limits put the hand within 2 mm?

The controller is pure: no bus, Zenoh, clock, emulator or disk. Given the same :meth:`Controller.reset` and the
same sequence of :class:`TickInput`, it returns the same sequence of :class:`TickOutput` (bit for bit; only the
phase times, taken with the stopwatch the caller passes in, differ) — which is what ``jamesd replay`` checks.

Modes (:class:`ControlMode`, decided by the loop): ``active`` follows the newest valid target (and holds still
without one), ``held`` keeps the posture the boards were heading to when the hold began and ignores targets,
``fault`` commands nothing (zero velocity; the loop has stopped the boards). A non-finite joint angle or velocity,
a non-finite hand position or a non-finite command found in this tick gives :attr:`Result.FAULT` with the reason
in :attr:`TickOutput.fault`; the loop then stops the plant.

Units: joint angles rad, joint velocities rad/s, positions m, velocities m/s, times s.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from jamesd.config import Config
from jamesd.control.clik import CLIK
from jamesd.control.kinematics import ArmKinematics
from jamesd.control.safety import SafetyLayer
from jamesd.planner import joint
from jamesd.planner.network import Network
from jamesd.planner.posture import PosturePlanner
from jamesd.planner.rh import ReferencePlanner
from jamesd.planner.target import TargetTracker

PlannerWeights = Network | joint.JointNetwork | None
"""What the configured planner needs (``compose.load_weights``): Cartesian weights, joint weights, or nothing
(``ik``)."""

CONTROL_PHASES: tuple[str, ...] = ("kinematics", "plan", "clik", "safety", "reach")
"""The controller's phases, in order (:attr:`TickOutput.phase_us`)."""


class ControlMode(enum.StrEnum):
    """What the loop asks of the controller this tick."""

    ACTIVE = "active"  # follow the newest valid target; hold still without one
    HELD = "held"  # operator hold: keep the posture, ignore targets
    FAULT = "fault"  # a watchdog fired: command nothing


class Result(enum.StrEnum):
    """What the controller did this tick (the state's ``result``)."""

    OK = "ok"  # following the target, the command unchanged by the safety layer
    HOLDING = "holding"  # holding the posture (no target yet, or held)
    LIMITED = "limited"  # following; the safety layer scaled or clamped the command
    UNREACHABLE = "unreachable"  # following a target that no posture inside the joint limits reaches
    FAULT = "fault"  # zero command: fault mode, or a non-finite value in this tick (see TickOutput.fault)


@dataclass
class TickInput:
    """Everything one tick of the controller depends on (a recording holds one per tick; replay feeds them back).

    Attributes:
        q: measured joint angles [n] (rad, model convention).
        qd: measured joint velocities [n] (rad/s).
        target: the newest valid target [3] (m, base frame), or None before the first.
        dt: time since the previous tick (s): the loop period times (1 + periods skipped).
        mode: :class:`ControlMode`.
        target_time: the time of the target sample (s): its message's ``stamp`` when it has one, else when it
            arrived (the loop's clock); a new value is a new sample (the target tracker estimates the target's
            velocity from them). None: unknown (the tracker then uses its own tick clock).
    """

    q: np.ndarray
    qd: np.ndarray
    target: np.ndarray | None
    dt: float
    mode: ControlMode
    target_time: float | None = None


@dataclass
class TickOutput:
    """The controller's answer for one tick (the buffers are the controller's, rewritten by the next update).

    Attributes:
        qd_cmd: safe joint-velocity command [n] (rad/s); zero when holding or on a fault.
        q_cmd: joint reference for the boards [n] (rad): the integral of the safe command near the measured q,
            or the held posture.
        x: hand position from the measured q [3] (m); NaN when it could not be computed.
        x_ref, xd_ref: the reference the command follows [3] (m, m/s): the planner's x*, x*dot when following,
            the held posture's hand and 0 when holding; NaN on a fault (nothing planned).
        result: :class:`Result`.
        reachable: with a target, whether some posture inside the configured joint limits puts the hand within
            ``reach_tol_m`` of it; None without a target.
        saturated: the safety layer scaled or clamped this tick's command.
        limited: per joint, the safety layer clamped it at its limit [n] (bool).
        fault: why the result is FAULT when this tick found it (None otherwise, also in fault mode).
        phase_us: the time of each of :data:`CONTROL_PHASES` (µs), from the caller's stopwatch (0 without one).
    """

    qd_cmd: np.ndarray
    q_cmd: np.ndarray
    x: np.ndarray
    x_ref: np.ndarray
    xd_ref: np.ndarray
    result: Result = Result.HOLDING
    reachable: bool | None = None
    saturated: bool = False
    limited: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    fault: str | None = None
    phase_us: np.ndarray = field(default_factory=lambda: np.zeros(len(CONTROL_PHASES)))


class Controller:
    """Kinematics, target tracker, planner (CLIK for the Cartesian one), safety and the joint reference of one arm,
    stepped by :meth:`update`.

    Args:
        cfg: the configuration (robot, clik, safety, planner, loop sections); ``cfg.planner.kind`` picks the planner.
        net: the planner's weights (:func:`jamesd.compose.load_weights`): a Cartesian :class:`Network` for
            ``cartesian``, a :class:`~jamesd.planner.joint.JointNetwork` for ``joint``, None for ``ik``.
        period_s: the loop period (s); must divide the neural planners' step ``net.dt``.
        hold_s: how long the plant may keep executing one command (s): the safety layer bounds each command over
            this horizon so that no joint crosses its limit before the next one (the board driver's position
            look-ahead, at least the period).
        kinematics: the arm's kinematics (built from ``cfg.robot`` when None).
        reach: the reachability check (``update(target | None, q) -> bool | None``); None leaves ``reachable``
            None.
        stopwatch: a monotonic clock in ns for the per-phase times (e.g. ``time.perf_counter_ns``); None: no
            timing, the output's ``phase_us`` stays 0.

    Raises:
        ValueError: inconsistent limits, gains or period, or weights that do not fit the planner kind (the
            components' own checks; :class:`~jamesd.planner.joint.JointWeightsError` is one).
    """

    def __init__(self, cfg: Config, net: PlannerWeights, period_s: float, hold_s: float, *,
                 kinematics: ArmKinematics | None = None, reach: ReachCheck | None = None,
                 stopwatch: Callable[[], int] | None = None) -> None:
        self.kin = kinematics if kinematics is not None else ArmKinematics(cfg.robot)
        self.q_min = np.array(self.kin.q_min, dtype=float)
        self.q_max = np.array(self.kin.q_max, dtype=float)
        self.n = len(self.q_min)
        if not (math.isfinite(hold_s) and hold_s >= period_s > 0.0):
            raise ValueError(f"command hold time {hold_s} s must be finite and >= the period {period_s} s")
        self.period_s = float(period_s)
        self.hold_s = float(hold_s)
        pc = cfg.planner
        self.kind = pc.kind
        self.safety = SafetyLayer(cfg.safety, self.q_min, self.q_max)
        self.tracker = TargetTracker(window_s=pc.target_window_s, jump_m=pc.target_jump_m,
                                     timeout_s=pc.target_timeout_s, speed_max_m_s=pc.target_speed_max_m_s)
        self.clik: CLIK | None = None
        self.planner: ReferencePlanner | joint.JointPlanner | PosturePlanner
        if self.kind == "cartesian":
            if not isinstance(net, Network):
                raise ValueError("planner.kind = cartesian needs Cartesian planner weights (planner.weights)")
            self.clik = CLIK(cfg.clik, self.q_min, self.q_max)
            self.planner = ReferencePlanner(net, period_s, pc.resync_distance_m)
        elif self.kind == "joint":
            if not isinstance(net, joint.JointNetwork):
                raise ValueError("planner.kind = joint needs joint-planner weights (planner.joint_weights)")
            self.planner = joint.JointPlanner(net, period_s, cfg.robot)
        elif self.kind == "ik":
            self.planner = PosturePlanner(self.kin, self.q_min, self.q_max, self.safety.qd_max,
                                          math.radians(pc.ik_accel_deg_s2), math.radians(pc.ik_jerk_deg_s3),
                                          period_s, margin_rad=self.safety.margin,
                                          evaluations_per_tick=pc.ik_evaluations_per_tick, feedback=pc.ik_feedback)
        else:
            raise ValueError(f"unknown planner kind {self.kind!r}")
        self.reach = reach
        self.band = math.radians(cfg.loop.reference_band_deg)  # |q_ref − q| bound (rad)
        self._stopwatch = stopwatch
        n = self.n
        self._out = TickOutput(qd_cmd=np.zeros(n), q_cmd=np.zeros(n), x=np.full(3, math.nan),
                               x_ref=np.full(3, math.nan), xd_ref=np.zeros(3), limited=np.zeros(n, dtype=bool))
        self._q_ref = np.zeros(n)  # the joint reference the boards follow (rad)
        self._q_hold = np.zeros(n)  # the posture held while not following (rad)
        self._x_hold = np.zeros(3)  # its hand position (m)
        self._mode = ControlMode.ACTIVE
        self._following = False  # the planner is running toward a target
        self._saturated = False  # the previous command was changed by the safety layer (CLIK anti-windup)

    # ----------------------------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray) -> None:
        """Start holding the posture ``q`` [n] (rad): activation, before the first :meth:`update`."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,) or not np.isfinite(q).all():
            raise ValueError(f"reset needs {self.n} finite joint angles, not {q.tolist()}")
        self._q_ref[:] = q
        self._hold_at(q)
        self._mode = ControlMode.ACTIVE
        self._following = False
        self._saturated = False
        self.tracker.reset()
        if self.clik is not None:
            self.clik.reset()
        if isinstance(self.planner, ReferencePlanner):
            self.planner.deactivate()

    def _hold_at(self, q: np.ndarray) -> None:
        self._q_hold[:] = q
        self._x_hold[:] = self.kin.fk(self._q_hold)

    def _start_following(self, q: np.ndarray, x: np.ndarray) -> None:
        """The first target, or resume after a hold: every planner starts from the measured arm, at rest."""
        self.tracker.reset()
        planner = self.planner
        if isinstance(planner, ReferencePlanner):
            planner.reset(x)
            assert self.clik is not None
            self.clik.reset()
        elif isinstance(planner, joint.JointPlanner):
            planner.reset()
        else:
            planner.reset(q)

    # ----------------------------------------------------------------------------------------------------------
    def update(self, inp: TickInput) -> TickOutput:
        """One tick (see the module docstring); returns this controller's :class:`TickOutput` buffers."""
        out = self._out
        watch = self._stopwatch
        t = watch() if watch is not None else 0
        out.phase_us[:] = 0.0
        out.x[:] = math.nan
        out.fault = None
        out.limited[:] = False
        out.saturated = False
        q, qd = inp.q, inp.qd
        target = inp.target
        if inp.mode == ControlMode.HELD and self._mode != ControlMode.HELD:
            self._hold_at(self._q_ref)  # where the boards are already heading: no step back
        self._mode = inp.mode

        # -- kinematics
        if not np.isfinite(q).all():
            return self._fault(f"non-finite joint angle {q.tolist()}")
        if not np.isfinite(qd).all():
            return self._fault(f"non-finite joint velocity {qd.tolist()}")
        x, J = self.kin.fk_jac(q)
        out.x[:] = x
        if not np.isfinite(x).all():
            return self._fault("non-finite hand position")
        t = self._mark(0, t)
        if inp.mode == ControlMode.FAULT:
            return self._fault(None)

        # -- plan
        follow = inp.mode == ControlMode.ACTIVE and target is not None
        if follow and not self._following:  # first target, or resume after a hold: start from the arm
            self._start_following(q, x)
        self._following = follow
        if not follow:
            return self._hold(target, q, t)
        goal, goal_vel = self.tracker.update(target, inp.target_time, inp.dt)
        planner = self.planner
        if isinstance(planner, ReferencePlanner):
            x_ref, xd_ref = planner.step(goal, x, goal_vel, new_target=self.tracker.new)
            out.x_ref[:] = x_ref
            out.xd_ref[:] = xd_ref
            t = self._mark(1, t)
            # -- CLIK, with the intervals the joint limits allow over the hold time
            bounds = self.safety.bounds(q, self.hold_s)
            assert self.clik is not None
            qdot = self.clik.step(x_ref, xd_ref, x, J, q, inp.dt, self._saturated, bounds)
            t = self._mark(2, t)
        else:
            if isinstance(planner, joint.JointPlanner):
                qdot = planner.step(q, goal)
                q_plan, qd_plan = self._q_ref, qdot  # the planned joint motion: the boards' reference
            else:
                qdot = planner.step(q, goal, goal_vel, inp.dt)
                q_plan, qd_plan = planner.q_plan, planner.v_plan
            x_ref, J_ref = self.kin.fk_jac(q_plan)
            out.x_ref[:] = x_ref
            np.dot(J_ref, qd_plan, out=out.xd_ref)
            t = self._mark(1, t)
            t = self._mark(2, t)

        # -- safety
        res = self.safety.apply(q, qdot, self.hold_s)
        if res.fault is not None:
            return self._fault(f"safety: {res.fault}")
        self._saturated = res.saturated
        out.saturated = res.saturated
        out.limited[:] = res.limited
        out.qd_cmd[:] = res.qdot
        # q_ref += qdot·dt, kept within ±band of the measured angle and inside the joint limits
        q_ref = self._q_ref
        q_ref += res.qdot * inp.dt
        np.minimum(np.maximum(q_ref, q - self.band, out=q_ref), q + self.band, out=q_ref)  # np.clip, in ufuncs
        np.minimum(np.maximum(q_ref, self.q_min, out=q_ref), self.q_max, out=q_ref)  # the limits last: they win
        out.q_cmd[:] = q_ref
        t = self._mark(3, t)

        # -- reachability
        out.reachable = self._reachable(target, q)
        self._mark(4, t)
        if out.reachable is False:
            out.result = Result.UNREACHABLE
        else:
            out.result = Result.LIMITED if res.saturated else Result.OK
        return out

    # ----------------------------------------------------------------------------------------------------------
    def _mark(self, phase: int, t: int) -> int:
        watch = self._stopwatch
        if watch is None:
            return 0
        now = watch()
        self._out.phase_us[phase] = (now - t) * 1e-3
        return now

    def _reachable(self, target: np.ndarray | None, q: np.ndarray) -> bool | None:
        if self.reach is None:
            return None
        return self.reach.update(target, q)

    def _hold(self, target: np.ndarray | None, q: np.ndarray, t: int) -> TickOutput:
        """Hold the posture: zero velocity, the held posture as the joint reference (no target, or held)."""
        out = self._out
        self._saturated = False
        self._q_ref[:] = self._q_hold
        out.qd_cmd[:] = 0.0
        out.q_cmd[:] = self._q_hold
        out.x_ref[:] = self._x_hold
        out.xd_ref[:] = 0.0
        t = self._mark(1, t)
        out.reachable = self._reachable(target, q)
        self._mark(4, t)
        out.result = Result.HOLDING
        return out

    def _fault(self, reason: str | None) -> TickOutput:
        """Command nothing: zero velocity, the measured posture as reference, nothing planned."""
        out = self._out
        self._following = False
        self._saturated = False
        out.qd_cmd[:] = 0.0
        out.q_cmd[:] = self._q_ref
        out.x_ref[:] = math.nan
        out.xd_ref[:] = math.nan
        out.reachable = None
        out.result = Result.FAULT
        out.fault = reason
        return out


class ReachCheck(Protocol):
    """The reachability check the controller takes (:class:`jamesd.control.ik.ReachabilityCheck`)."""

    def update(self, target: np.ndarray | None, q: np.ndarray) -> bool | None:
        """True/False for ``target`` [3] (m) from the posture ``q`` [n] (rad); None without a target."""
        ...
