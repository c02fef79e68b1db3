"""How fast each method reaches, and how well it follows a moving target (issue 14); prints tables, writes JSON.

    python benchmarks/reach.py [--reaches 20] [--seed 1] [--methods jamesd,jamesd-kin,jamesd-dir,joint,ruckig]
                               [--track-seconds 30] [--no-track] [--joint-weights FILE] [--json PATH]

**Reaches.** N seeded random reaches between two postures drawn inside Table I (``--posture-margin`` deg inside
every limit, default 10: outside the safety layer's 5° deceleration margin), kept when the hand moves 0.10–0.30 m.
For each, **T_lb = min over IK solutions q* of max_j |q*_j − q_j| / 25 °/s** (velocity bound only, infinite
acceleration), computed here by the benchmark's own minimax IK (:func:`minimax_ik`: SLSQP on (q*, t) under the
hand constraint, multi-start from bounded least-squares IK solutions, bounded by Table I). Per reach and method:

* time / T_lb, where the arrival time is the first time after which the hand stays within 1 cm of the target
  (``inf`` when it does not arrive within the run, 2.5·T_lb + 2 s);
* final error (mm) at the end of the run; peak |q̇| per joint (deg/s); path length ratio (the hand's path over the
  straight distance); peak |q⃛| of the commanded motion (second difference of the commanded velocity, deg/s³);
  velocity sign changes (max over joints of the sign changes of its commanded velocity, ignoring |v| < 0.5 °/s:
  more than 1 is chatter); whether any command exceeded ±25 °/s or left a limit; the share of the ticks before
  arrival at which some joint is commanded at ≥ 99 % of 25 °/s ("at 25 deg/s": how much of the reach the arm
  moves as fast as it can). For the Cartesian methods the benchmark also counts, per tick, what bound the command:
  the safety layer's uniform speed scaling, its limit clamp, the CLIK's held joints, the direction-keeping scale,
  and the planner's re-syncs and the reference's lead over the hand ("where the time goes").

**Moving target.** A Lissajous path around a reachable point (amplitudes 4, 4, 2 cm; 0.10, 0.15, 0.07 Hz;
phases 0, π/2, 0), sampled at 30 Hz by the "vision" and held between samples; hand-to-target RMS and max after
the first 5 s, and the lag τ that best explains the error (the τ minimising the RMS of x(t) − target(t − τ)).

**Methods.** ``jamesd``: the default configuration through the real control path (``jamesd.sim``: the
Controller with the receding-horizon Cartesian planner, ``reach`` weights, CLIK and safety, the board driver, CAN
frames, the emulated firmware and MuJoCo arm). The others run in a kinematic loop (below), composed here from the
components: ``jamesd-kin``: the same planner + CLIK with the safety layer's bounds + safety layer;
``jamesd-nobounds``: the same without the CLIK's bounds; ``jamesd-dir``: saturation that keeps the direction (the
CLIK's command scaled as a whole so that every joint fits its safety interval, instead of clipping joints one by
one); ``joint``: the Remark-4 joint-space planner (:mod:`jamesd.planner.joint`) + the safety layer; ``ruckig``: the
reference, IK (the same minimax solution as T_lb; for the moving target the IK solution nearest the current
posture) + a Ruckig joint-space trajectory (25 °/s, 200 °/s², 2000 °/s³) + the safety layer.

**Which rows are the real path.** :func:`run_through_control_path` is the one function that runs a method. For
``jamesd`` it is ``jamesd.sim`` (the arm settles during the bring-up, so that row's T_lb is computed from the
posture measured when the reach starts). For every other method it is a KINEMATIC loop at 10 ms, not yet the real
path: the commanded velocity is integrated exactly (q += q̇·dt: no board PID, no CAN, no emulated firmware, no
driver position cap), because the Controller has no joint planner, direction-keeping saturation or Ruckig yet.
Tables mark those rows "(kin)"; the JSON's ``loop`` names each method's path.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import format_table, machine_info, machine_line, write_json

from jamesd.can.boards import MIN_LOOKAHEAD_PERIODS
from jamesd.config import CLIKConfig, PlannerConfig, RobotConfig, SafetyConfig
from jamesd.control.clik import CLIK
from jamesd.control.kinematics import ArmKinematics
from jamesd.control.safety import SafetyLayer
from jamesd.model.fk import ClosedFormArm
from jamesd.planner import joint, network
from jamesd.planner.rh import ReferencePlanner

ROBOT = RobotConfig()
ARM = ClosedFormArm(ROBOT)
QD_MAX = math.radians(25.0)  # rad/s
PERIOD_S = 0.01
ARRIVE_M = 0.01
CHATTER_DEG_S = 0.5
RUCKIG_ACC_DEG_S2 = 200.0
RUCKIG_JERK_DEG_S3 = 2000.0
LISSAJOUS_AMP_M = (0.04, 0.04, 0.02)
LISSAJOUS_HZ = (0.10, 0.15, 0.07)
LISSAJOUS_PHASE = (0.0, math.pi / 2, 0.0)
VISION_HZ = 30.0
TRACK_SKIP_S = 5.0
METHODS = ("jamesd", "jamesd-kin", "jamesd-nobounds", "jamesd-dir", "joint", "ruckig")
DEFAULT_METHODS = ("jamesd", "jamesd-kin", "jamesd-dir", "joint", "ruckig")
REAL_PATH = ("jamesd",)  # the methods run through jamesd.sim (the whole --virtual path); the others: kinematic
SETTLE_S = 0.2  # simulated seconds of holding after the bring-up, before the first target
JOINT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "joint_reach_rh.npz"
SAFETY_DT = max(PERIOD_S, 0.02, MIN_LOOKAHEAD_PERIODS * PERIOD_S)  # the daemon's safety hold time at 10 ms


# ---------------------------------------------------------------------------------------------------------------
# Reaches and the lower bound T_lb


@dataclass
class Reach:
    """One reach: start posture q0 [4] (rad), the goal posture it was drawn from, target [3] (m), distance (m)."""

    q0: np.ndarray
    q_goal: np.ndarray
    target: np.ndarray
    distance: float


def sample_reaches(n: int, seed: int, margin_deg: float = 10.0, d_min: float = 0.10,
                   d_max: float = 0.30) -> list[Reach]:
    """n random reaches between postures ``margin_deg`` inside Table I whose hand distance is in [d_min, d_max]."""
    rng = np.random.default_rng(seed)
    m = math.radians(margin_deg)
    out: list[Reach] = []
    while len(out) < n:
        a = rng.uniform(ARM.q_min + m, ARM.q_max - m)
        b = rng.uniform(ARM.q_min + m, ARM.q_max - m)
        xa, xb = ARM.fk(a), ARM.fk(b)
        d = float(np.linalg.norm(xb - xa))
        if d_min <= d <= d_max:
            out.append(Reach(a, b, xb, d))
    return out


def ik_solutions(target: np.ndarray, starts: list[np.ndarray], tol_m: float = 1e-7) -> list[np.ndarray]:
    """Bounded least-squares IK (Table I) from each start; the solutions that reach the target within tol_m."""
    sols = []
    for s in starts:
        r = least_squares(lambda q: ARM.fk(q) - target, np.clip(s, ARM.q_min, ARM.q_max),
                          jac=lambda q: ARM.fk_jac(q)[1], bounds=(ARM.q_min, ARM.q_max),
                          xtol=1e-14, ftol=1e-14, gtol=1e-14)
        if np.linalg.norm(r.fun) <= tol_m:
            sols.append(r.x)
    return sols


def minimax_ik(q0: np.ndarray, target: np.ndarray, rng: np.random.Generator, *, extra_starts: tuple = (),
               n_random: int = 6) -> tuple[float, np.ndarray]:
    """T_lb (s) and the IK solution q* that attains it: min over q* with x(q*) = target, q* in Table I, of
    max_j |q*_j − q0_j| / 25 °/s.

    Nonconvex: SLSQP on (q*, t) (minimise t subject to x(q*) = target and |q*_j − q0_j| ≤ t·U) from every
    least-squares IK solution found from q0, ``extra_starts`` and ``n_random`` random postures; the best feasible
    point (hand within 1e-6 m, inside the limits) wins. ValueError when no IK solution is found.
    """
    starts = [q0, *extra_starts, *(rng.uniform(ARM.q_min, ARM.q_max) for _ in range(n_random))]
    sols = ik_solutions(target, starts)
    if not sols:
        raise ValueError(f"no IK solution found for target {target.tolist()}")
    U = QD_MAX
    e4 = np.eye(5)

    def hand(z: np.ndarray) -> np.ndarray:
        return ARM.fk(z[:4]) - target

    def hand_jac(z: np.ndarray) -> np.ndarray:
        return np.hstack([ARM.fk_jac(z[:4])[1], np.zeros((3, 1))])

    cons: list[dict[str, Any]] = [{"type": "eq", "fun": hand, "jac": hand_jac}]
    for j in range(4):
        cons.append({"type": "ineq", "fun": lambda z, j=j: z[4] * U - (z[j] - q0[j]),
                     "jac": lambda z, j=j: U * e4[4] - e4[j]})
        cons.append({"type": "ineq", "fun": lambda z, j=j: z[4] * U + (z[j] - q0[j]),
                     "jac": lambda z, j=j: U * e4[4] + e4[j]})
    best_t, best_q = math.inf, sols[0]
    for qs in sols:
        t0 = float(np.max(np.abs(qs - q0))) / U
        if t0 < best_t:
            best_t, best_q = t0, qs
        res = minimize(lambda z: z[4], np.append(qs, t0), jac=lambda z: e4[4], constraints=cons,
                       bounds=[*zip(ARM.q_min, ARM.q_max, strict=True), (0.0, None)], method="SLSQP",
                       options={"maxiter": 300, "ftol": 1e-12})
        q = res.x[:4]
        if (np.linalg.norm(hand(res.x)) <= 1e-6 and np.all(q >= ARM.q_min - 1e-9)
                and np.all(q <= ARM.q_max + 1e-9)):
            t = float(np.max(np.abs(q - q0))) / U
            if t < best_t:
                best_t, best_q = t, np.clip(q, ARM.q_min, ARM.q_max)
    return best_t, best_q


# ---------------------------------------------------------------------------------------------------------------
# Methods: one object per run, tick(q, target) -> the safe joint-velocity command (rad/s)


class CartesianMethod:
    """Today's path: ReferencePlanner (Cartesian RH planner) → CLIK → safety layer.

    ``bounds``: give the CLIK the safety layer's per-joint intervals (re-solve when one binds);
    ``keep_direction``: instead, scale the CLIK's whole command so that every joint fits its interval and ±25 °/s
    (the saturation that keeps the direction: issue 14 item 2, measured here before it is built into the core).
    """

    def __init__(self, q0: np.ndarray, *, bounds: bool = True, keep_direction: bool = False) -> None:
        self.kin = ArmKinematics(ROBOT)
        self.planner = ReferencePlanner(network.load(network.DEFAULT_WEIGHTS, PERIOD_S), PERIOD_S,
                                        PlannerConfig().resync_distance_m)
        q_min, q_max = np.radians(ROBOT.q_min), np.radians(ROBOT.q_max)
        self.clik = CLIK(CLIKConfig(), q_min, q_max)
        self.safety = SafetyLayer(SafetyConfig(), q_min, q_max)
        self.bounds = bounds
        self.keep_direction = keep_direction
        self.saturated = False
        self.planner.reset(self.kin.fk(q0))
        # where the time goes: ticks whose command was scaled for ±25 °/s, clamped at a limit, re-solved by the
        # CLIK with a joint held at its bound, and the reference's lead over the hand (m)
        self.counts = {"ticks": 0, "speed_scaled": 0, "limit_clamped": 0, "clik_held": 0, "direction_scaled": 0}
        self.lead_m: list[float] = []

    def diagnostics(self) -> dict[str, Any]:
        """Shares of the ticks per cause, the planner's re-syncs and the reference's lead over the hand."""
        n = max(1, self.counts["ticks"])
        lead = np.array(self.lead_m) if self.lead_m else np.zeros(1)
        return {**{f"{k}_share": v / n for k, v in self.counts.items() if k != "ticks"},
                "resyncs": self.planner.resyncs, "speed_capped": self.planner.speed_capped,
                "ref_lead_mm_median": float(np.median(lead) * 1e3), "ref_lead_mm_max": float(lead.max() * 1e3)}

    def tick(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        x, J = self.kin.fk_jac(q)
        x_ref, xd_ref = self.planner.step(target, x)
        self.lead_m.append(float(np.linalg.norm(x_ref - x)))
        lo, hi = self.safety.bounds(q, SAFETY_DT)
        use_bounds = (lo, hi) if self.bounds and not self.keep_direction else None
        qd = self.clik.step(x_ref, xd_ref, x, J, q, PERIOD_S, self.saturated, use_bounds).copy()
        scaled = False
        if self.keep_direction:
            s = 1.0
            for i in range(4):
                cap_hi, cap_lo = min(hi[i], QD_MAX), max(lo[i], -QD_MAX)
                if qd[i] > cap_hi:
                    s = min(s, cap_hi / qd[i])
                elif qd[i] < cap_lo:
                    s = min(s, cap_lo / qd[i])
            if s < 1.0:
                qd *= max(s, 0.0)
                scaled = True
        res = self.safety.apply(q, qd, SAFETY_DT)
        self.saturated = res.saturated or scaled
        c = self.counts
        c["ticks"] += 1
        c["speed_scaled"] += res.scale < 1.0
        c["limit_clamped"] += bool(res.limited.any())
        c["clik_held"] += bool(self.clik.last_held.any())
        c["direction_scaled"] += scaled
        return res.qdot.copy()


class JointMethod:
    """The Remark-4 joint-space planner → safety layer."""

    def __init__(self, q0: np.ndarray, weights: Path = JOINT_WEIGHTS) -> None:
        self.planner = joint.JointPlanner(joint.load(weights), PERIOD_S, ROBOT)
        q_min, q_max = np.radians(ROBOT.q_min), np.radians(ROBOT.q_max)
        self.safety = SafetyLayer(SafetyConfig(), q_min, q_max)

    def tick(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        qd = self.planner.step(q, target)
        return self.safety.apply(q, qd, SAFETY_DT).qdot.copy()


class RuckigMethod:
    """IK + Ruckig joint-space trajectory (the reference): a new target gets an IK solution (``ik``), Ruckig
    plans to it from its current state (online, every tick), the command is the velocity that lands on Ruckig's
    next position."""

    def __init__(self, q0: np.ndarray, ik: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> None:
        from ruckig import InputParameter, OutputParameter, Ruckig

        self.otg = Ruckig(4, PERIOD_S)
        self.inp = InputParameter(4)
        self.out = OutputParameter(4)
        self.inp.current_position = q0.tolist()
        self.inp.current_velocity = [0.0] * 4
        self.inp.current_acceleration = [0.0] * 4
        self.inp.target_position = q0.tolist()
        self.inp.target_velocity = [0.0] * 4
        self.inp.max_velocity = [QD_MAX] * 4
        self.inp.max_acceleration = [math.radians(RUCKIG_ACC_DEG_S2)] * 4
        self.inp.max_jerk = [math.radians(RUCKIG_JERK_DEG_S3)] * 4
        self.ik = ik
        self.last_target: np.ndarray | None = None
        q_min, q_max = np.radians(ROBOT.q_min), np.radians(ROBOT.q_max)
        self.safety = SafetyLayer(SafetyConfig(), q_min, q_max)

    def tick(self, q: np.ndarray, target: np.ndarray) -> np.ndarray:
        if self.last_target is None or not np.array_equal(target, self.last_target):
            self.last_target = target.copy()
            self.inp.target_position = self.ik(np.array(self.inp.target_position), target).tolist()
        self.otg.update(self.inp, self.out)
        self.out.pass_to_input(self.inp)
        qd = (np.array(self.out.new_position) - q) / PERIOD_S
        return self.safety.apply(q, qd, SAFETY_DT).qdot.copy()


def make_method(name: str, q0: np.ndarray, *, ik: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                joint_weights: Path = JOINT_WEIGHTS) -> Any:
    """A fresh controller of the named method starting at posture q0."""
    if name == "jamesd-kin":
        return CartesianMethod(q0, bounds=True)
    if name == "jamesd-nobounds":
        return CartesianMethod(q0, bounds=False)
    if name == "jamesd-dir":
        return CartesianMethod(q0, keep_direction=True)
    if name == "joint":
        return JointMethod(q0, joint_weights)
    if name == "ruckig":
        if ik is None:
            raise ValueError("the ruckig method needs an IK function")
        return RuckigMethod(q0, ik)
    raise ValueError(f"unknown method {name!r} (known: {', '.join(METHODS)})")


# ---------------------------------------------------------------------------------------------------------------
# The loop


@dataclass
class Trace:
    """A run: times t [T+1] (s), joint angles q [T+1, 4] (rad), commands qd [T, 4] (rad/s), hand x [T+1, 3] and
    the newest target seen at each tick target [T+1, 3] (m)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    x: np.ndarray
    target: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)


def run_through_control_path(method: str, q0: np.ndarray, target_at: Callable[[float], np.ndarray],
                             duration_s: float, **method_kwargs: Any) -> Trace:
    """Run a method from posture q0 (at rest) for duration_s, the target given by target_at(t).

    ``jamesd`` (the default configuration) runs through the REAL CONTROL PATH: :class:`jamesd.sim.Simulation`,
    the whole ``jamesd --virtual`` path in one process on simulated time (target payload → Controller → CAN
    frames → emulated firmware and MuJoCo arm → feedback), the emulator started at q0; the trace starts after
    the bring-up and SETTLE_S of holding, at the posture measured then (``extra["q_start"]``), and its commands
    are the state's ``qd_cmd``.

    Every other method runs in a KINEMATIC LOOP, NOT YET THE REAL CONTROL PATH (the Controller has no such
    planner or saturation yet): each 10 ms tick is "controller → safe command → q += q̇·dt" (ideal joint
    tracking: no board PID, CAN, firmware emulation or driver position cap).
    """
    if method in REAL_PATH:
        return _run_simulated(q0, target_at, duration_s)
    ctl = make_method(method, q0, **method_kwargs)
    n = round(duration_s / PERIOD_S)
    t = np.arange(n + 1) * PERIOD_S
    q = np.empty((n + 1, 4))
    qd = np.empty((n, 4))
    tg = np.empty((n + 1, 3))
    q[0] = q0
    for k in range(n):
        tg[k] = target_at(t[k])
        qd[k] = ctl.tick(q[k], tg[k])
        q[k + 1] = q[k] + PERIOD_S * qd[k]
    tg[n] = target_at(t[n])
    extra = ctl.diagnostics() if hasattr(ctl, "diagnostics") else {}
    return Trace(t, q, qd, ARM.fk(q), tg, {"q_start": q0, "path": "kinematic", **extra})


def _run_simulated(q0: np.ndarray, target_at: Callable[[float], np.ndarray], duration_s: float) -> Trace:
    """:func:`run_through_control_path` for ``jamesd``: jamesd.sim with the default configuration."""
    from jamesd.sim import Simulation

    with Simulation(emulator_options={"start_q_deg": tuple(np.degrees(q0).tolist())}) as sim:
        sim.run(SETTLE_S)
        n = round(duration_s / sim.period_s)
        q = np.empty((n + 1, 4))
        qd = np.empty((n, 4))
        tg = np.empty((n + 1, 3))
        q[0] = np.radians(sim.state["q"])
        last: np.ndarray | None = None
        for k in range(n):
            tg[k] = target_at(k * sim.period_s)
            if last is None or not np.array_equal(tg[k], last):  # the vision publishes each new sample once
                sim.target(tg[k].tolist())
                last = tg[k].copy()
            sim.step()
            st = sim.state
            qd[k] = np.radians(st["qd_cmd"])
            q[k + 1] = np.radians(st["q"])
        tg[n] = target_at(n * sim.period_s)
    t = np.arange(n + 1) * sim.period_s
    return Trace(t, q, qd, ARM.fk(q), tg, {"q_start": q[0], "path": "jamesd.sim"})


# ---------------------------------------------------------------------------------------------------------------
# Metrics


def sign_changes(qd: np.ndarray, ignore_deg_s: float = CHATTER_DEG_S) -> int:
    """Max over joints of the sign changes of a commanded velocity [T, 4] (rad/s), ignoring |v| < ignore."""
    out = 0
    for j in range(qd.shape[1]):
        v = qd[:, j][np.abs(qd[:, j]) >= math.radians(ignore_deg_s)]
        out = max(out, int(np.count_nonzero(np.diff(np.sign(v)) != 0)))
    return out


def violations(tr: Trace) -> dict[str, bool]:
    """Whether any command exceeded ±25 °/s or any posture left Table I (1e-9 rad tolerance)."""
    return {"speed": bool(np.any(np.abs(tr.qd) > QD_MAX * (1 + 1e-9))),
            "limits": bool(np.any(tr.q < ARM.q_min - 1e-9) or np.any(tr.q > ARM.q_max + 1e-9))}


def reach_metrics(tr: Trace, target: np.ndarray, T_lb: float) -> dict[str, Any]:
    """The per-reach figures of the module docstring."""
    err = np.linalg.norm(tr.x - target, axis=1)
    far = np.nonzero(err >= ARRIVE_M)[0]
    if len(far) == 0:
        t_arr = 0.0
    elif far[-1] == len(err) - 1:
        t_arr = math.inf
    else:
        t_arr = float(tr.t[far[-1] + 1])
    path = float(np.sum(np.linalg.norm(np.diff(tr.x, axis=0), axis=1)))
    straight = float(np.linalg.norm(target - tr.x[0]))
    jerk = np.diff(tr.qd, n=2, axis=0) / PERIOD_S ** 2 if len(tr.qd) > 2 else np.zeros((1, 4))
    moving = tr.t[:-1] < min(t_arr, tr.t[-1])
    at_speed = np.abs(tr.qd).max(axis=1) >= 0.99 * QD_MAX
    return {"T_lb_s": T_lb, "arrival_s": t_arr, "ratio": t_arr / T_lb if T_lb > 0 else math.nan,
            "at_speed_share": float(at_speed[moving].mean()) if moving.any() else 0.0,
            "final_error_mm": float(err[-1] * 1e3),
            "peak_qd_deg_s": np.degrees(np.abs(tr.qd).max(axis=0)).tolist(),
            "path_ratio": path / straight if straight > 0 else math.nan,
            "peak_jerk_deg_s3": float(np.degrees(np.abs(jerk).max())),
            "sign_changes": sign_changes(tr.qd), **{f"violation_{k}": v for k, v in violations(tr).items()}}


def lissajous(center: np.ndarray) -> Callable[[float], np.ndarray]:
    """The moving target's true position at time t (m)."""
    amp, hz, ph = np.array(LISSAJOUS_AMP_M), np.array(LISSAJOUS_HZ), np.array(LISSAJOUS_PHASE)
    return lambda t: center + amp * np.sin(2.0 * math.pi * hz * t + ph)


def vision(path: Callable[[float], np.ndarray], hz: float = VISION_HZ) -> Callable[[float], np.ndarray]:
    """What the loop sees: the path sampled at ``hz`` and held (the newest sample at time t)."""
    return lambda t: path(math.floor(t * hz + 1e-9) / hz)


def tracking_metrics(tr: Trace, path: Callable[[float], np.ndarray]) -> dict[str, Any]:
    """RMS and max of the hand-to-true-target distance after TRACK_SKIP_S, and the best-explaining lag."""
    keep = tr.t >= TRACK_SKIP_S
    true = np.array([path(t) for t in tr.t])
    d = np.linalg.norm(tr.x - true, axis=1)[keep]
    lags = np.arange(0.0, 2.0 + 1e-9, 0.01)
    rms_at = [float(np.sqrt(np.mean(np.sum((tr.x[keep] - np.array([path(t - L) for t in tr.t[keep]])) ** 2,
                                              axis=1)))) for L in lags]
    jerk = np.diff(tr.qd, n=2, axis=0) / PERIOD_S ** 2
    return {"rms_mm": float(np.sqrt(np.mean(d * d)) * 1e3), "max_mm": float(d.max() * 1e3),
            "lag_s": float(lags[int(np.argmin(rms_at))]), "rms_at_lag_mm": float(min(rms_at) * 1e3),
            "peak_qd_deg_s": float(np.degrees(np.abs(tr.qd).max())),
            "peak_jerk_deg_s3": float(np.degrees(np.abs(jerk).max())),
            "sign_changes_after_skip": sign_changes(tr.qd[keep[:-1]]),
            **{f"violation_{k}": v for k, v in violations(tr).items()}}


def nearest_ik(q_near: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The IK solution found from q_near (bounded least squares; the nearest point if the target is out of
    reach)."""
    r = least_squares(lambda q: ARM.fk(q) - target, np.clip(q_near, ARM.q_min, ARM.q_max),
                      jac=lambda q: ARM.fk_jac(q)[1], bounds=(ARM.q_min, ARM.q_max), xtol=1e-12, ftol=1e-12)
    return r.x


# ---------------------------------------------------------------------------------------------------------------


def _label(method: str) -> str:
    """The method's table label: "(kin)" marks the rows of the kinematic loop (not yet the real path)."""
    return method if method in REAL_PATH else f"{method} (kin)"


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    r = np.array([x["ratio"] for x in rows])
    fe = np.array([x["final_error_mm"] for x in rows])
    return {"n": len(rows), "arrived": int(np.sum(np.isfinite(r))), "ratio_median": float(np.median(r)),
            "ratio_max": float(np.max(r)), "ratio_min": float(np.min(r)),
            "final_error_mm_median": float(np.median(fe)), "final_error_mm_max": float(fe.max()),
            "peak_qd_deg_s": float(max(max(x["peak_qd_deg_s"]) for x in rows)),
            "path_ratio_median": float(np.median([x["path_ratio"] for x in rows])),
            "at_speed_share_median": float(np.median([x["at_speed_share"] for x in rows])),
            "peak_jerk_deg_s3_median": float(np.median([x["peak_jerk_deg_s3"] for x in rows])),
            "sign_changes_max": int(max(x["sign_changes"] for x in rows)),
            "reaches_with_chatter": int(sum(x["sign_changes"] > 1 for x in rows)),
            "violations": int(sum(x["violation_speed"] or x["violation_limits"] for x in rows)),
            "diagnostics_mean": {k: float(np.mean([x["diagnostics"][k] for x in rows]))
                                 for k in (rows[0].get("diagnostics") or {})}}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reaches", type=int, default=20, help="random reaches (default 20)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the reaches (default 1)")
    ap.add_argument("--posture-margin", type=float, default=10.0, help="postures this far inside Table I (deg)")
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    ap.add_argument("--joint-weights", type=Path, default=JOINT_WEIGHTS, help="joint planner weights file")
    ap.add_argument("--track-seconds", type=float, default=30.0, help="moving-target run length (s)")
    ap.add_argument("--no-track", action="store_true", help="skip the moving target")
    ap.add_argument("--json", type=Path, help="result file (default benchmarks/results/reach.json)")
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r} (known: {', '.join(METHODS)})")
    if "joint" in methods and not args.joint_weights.exists():
        ap.error(f"--joint-weights {args.joint_weights}: no such file")
    before = machine_info()
    t_start = time.monotonic()
    reaches = sample_reaches(args.reaches, args.seed, args.posture_margin)
    rng = np.random.default_rng([args.seed, 2])
    lbs = [minimax_ik(r.q0, r.target, rng, extra_starts=(r.q_goal,)) for r in reaches]
    per: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    for r, (T_lb, q_star) in zip(reaches, lbs, strict=True):
        duration = 2.5 * T_lb + 2.0
        for m in methods:
            kw: dict[str, Any] = {"ik": lambda q, g, qs=q_star: qs} if m == "ruckig" else {}
            if m == "joint":
                kw["joint_weights"] = args.joint_weights
            tr = run_through_control_path(m, r.q0, lambda t, g=r.target: g, duration, **kw)
            lb = T_lb
            if m in REAL_PATH:  # the arm settles a little away from q0 during the bring-up: T_lb from where it is
                lb = minimax_ik(tr.q[0], r.target, rng, extra_starts=(q_star, r.q_goal))[0]
            diag = {k: v for k, v in tr.extra.items() if k not in ("q_start", "path")}
            per[m].append({"distance_m": r.distance, "path": tr.extra["path"], **reach_metrics(tr, r.target, lb),
                           "diagnostics": diag})
    summary = {m: _summary(rows) for m, rows in per.items()}
    print(f"Reaches: {args.reaches} random, 0.10-0.30 m, postures {args.posture_margin:g} deg inside Table I, "
          f"seed {args.seed}, 10 ms ticks; path: {', '.join(REAL_PATH)} through jamesd.sim (the real control path), "
          f"every other row a KINEMATIC loop (not yet the real path)")
    print(format_table(
        ["method", "arrived", "time/T_lb median", "max", "min", "final err median (mm)", "max", "peak |qd| (deg/s)",
         "at 25 deg/s", "path ratio", "peak jerk median (deg/s^3)", "sign chg max", "chatter reaches", "violations"],
        [[_label(m), f"{s['arrived']}/{s['n']}", f"{s['ratio_median']:.3f}", f"{s['ratio_max']:.3f}",
          f"{s['ratio_min']:.3f}", f"{s['final_error_mm_median']:.2f}", f"{s['final_error_mm_max']:.2f}",
          f"{s['peak_qd_deg_s']:.1f}", f"{s['at_speed_share_median']:.2f}", f"{s['path_ratio_median']:.2f}",
          f"{s['peak_jerk_deg_s3_median']:.0f}",
          s["sign_changes_max"], s["reaches_with_chatter"], s["violations"]] for m, s in summary.items()]))
    diag = {m: s["diagnostics_mean"] for m, s in summary.items() if s["diagnostics_mean"]}
    if diag:
        print("\nWhere the time goes (Cartesian methods; mean over the reaches of the share of ticks):")
        print(format_table(["method", "speed-scaled", "limit-clamped", "CLIK joint held", "direction-scaled",
                            "planner re-syncs", "ref lead median (mm)", "ref lead max (mm)"],
                           [[m, f"{d['speed_scaled_share']:.2f}", f"{d['limit_clamped_share']:.2f}",
                             f"{d['clik_held_share']:.2f}", f"{d['direction_scaled_share']:.2f}",
                             f"{d['resyncs']:.1f}", f"{d['ref_lead_mm_median']:.0f}", f"{d['ref_lead_mm_max']:.0f}"]
                            for m, d in diag.items()]))
    results: dict[str, Any] = {"loop": {m: ("jamesd.sim" if m in REAL_PATH else "kinematic") for m in methods},
                               "period_s": PERIOD_S,
                               "reaches": [{"q0_deg": np.degrees(r.q0).tolist(), "target_m": r.target.tolist(),
                                            "distance_m": r.distance, "T_lb_s": T, "q_star_deg":
                                            np.degrees(qs).tolist()} for r, (T, qs) in zip(reaches, lbs,
                                                                                           strict=True)],
                               "per_reach": per, "summary": summary}
    if not args.no_track:
        q_c = np.radians(ROBOT.start_q_deg)
        path = lissajous(ARM.fk(q_c))
        seen = vision(path)
        track: dict[str, Any] = {}
        for m in methods:
            kw = {"ik": nearest_ik} if m == "ruckig" else {}
            if m == "joint":
                kw["joint_weights"] = args.joint_weights
            tr = run_through_control_path(m, q_c, seen, args.track_seconds, **kw)
            track[m] = tracking_metrics(tr, path)
        print(f"\nMoving target: Lissajous {LISSAJOUS_AMP_M} m, {LISSAJOUS_HZ} Hz around the hand at "
              f"start_q_deg {list(ROBOT.start_q_deg)}, vision {VISION_HZ:g} Hz, {args.track_seconds:g} s, "
              f"figures after {TRACK_SKIP_S:g} s; {', '.join(REAL_PATH)} through jamesd.sim, the others kinematic")
        print(format_table(["method", "RMS (mm)", "max (mm)", "lag (s)", "RMS at lag (mm)", "peak |qd| (deg/s)",
                            "peak jerk (deg/s^3)", "sign chg", "violations"],
                           [[_label(m), f"{s['rms_mm']:.1f}", f"{s['max_mm']:.1f}", f"{s['lag_s']:.2f}",
                             f"{s['rms_at_lag_mm']:.1f}", f"{s['peak_qd_deg_s']:.1f}", f"{s['peak_jerk_deg_s3']:.0f}",
                             s["sign_changes_after_skip"], int(s["violation_speed"] or s["violation_limits"])]
                            for m, s in track.items()]))
        results["tracking"] = track
    results["seconds"] = round(time.monotonic() - t_start, 1)
    path_out = write_json("reach", results, args.json, machine_before=before)
    print(machine_line(before))
    print(f"wrote {path_out} ({results['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
