"""How fast each method reaches, and how well it follows a moving target (issue 14); prints tables, writes JSON.

    python benchmarks/reach.py [--reaches 20] [--seed 1] [--methods jamesd,ik,cartesian,joint,ruckig]
                               [--track-seconds 30] [--no-track] [--unstamped] [--joint-weights FILE] [--json PATH]

**Reaches.** N seeded random reaches between two postures drawn inside Table I (``--posture-margin`` deg inside
every limit, default 10: outside the safety layer's 5° deceleration margin), kept when the hand moves 0.10–0.30 m.
For each, **T_lb = min over IK solutions q* of max_j |q*_j − q_j| / 25 °/s** (velocity bound only, infinite
acceleration), computed here by the benchmark's own minimax IK (:func:`minimax_ik`: SLSQP on (q*, t) under the
hand constraint, multi-start from bounded least-squares IK solutions, bounded by Table I), from the posture the
reach really starts at (the arm settles a little during the bring-up). Per reach and method:

* time / T_lb, where the arrival time is the first time after which the hand stays within 1 cm of the target
  (``inf`` when it does not arrive within the run, 2.5·T_lb + 2 s);
* final error (mm) at the end of the run; overshoot (mm: how far the hand passes the target along the straight
  line from its start); peak |q̇| per joint (deg/s); path length ratio (the hand's path over the straight
  distance); peak |q⃛| of the commanded motion (second difference of the commanded velocity, deg/s³); velocity
  sign changes (max over joints of the sign changes of its commanded velocity, ignoring |v| < 0.5 °/s: more than 1
  is chatter); whether any command exceeded ±25 °/s or left a limit; the share of the ticks before arrival at
  which some joint is commanded at ≥ 99 % of 25 °/s ("at 25 deg/s"); the share of the ticks at which the safety
  layer scaled or clamped the command, and clamped a joint at its limit.

**Moving target.** A Lissajous path around a reachable point (amplitudes 4, 4, 2 cm; 0.10, 0.15, 0.07 Hz;
phases 0, π/2, 0), sampled at 30 Hz by the "vision" (each sample stamped with its time unless ``--unstamped``)
and held between samples; hand-to-target RMS and max after the first 5 s, the lag τ that best explains the error
(the τ minimising the RMS of x(t) − target(t − τ)), and the commanded velocity's reversals after 5 s (sign changes
summed over the joints, ignoring |v| < 0.5 °/s, and the shortest time between two of one joint) beside those of
the exact joint motion along the true path (nearest IK solution at every tick): a method that reverses more often,
or at shorter intervals, chatters.

**Methods**, every one through the REAL CONTROL PATH (:func:`run_through_control_path`: ``jamesd.sim``, the whole
``jamesd --virtual`` path on simulated time: target payloads → Controller → CAN frames → emulated firmware and
MuJoCo arm → feedback): ``jamesd``: the default configuration as shipped; ``ik``, ``cartesian``, ``joint``: the
default configuration with that ``planner.kind`` (the goal posture by minimax IK and a straight joint move; the
paper's Cartesian receding-horizon planner with the ``reach`` weights and CLIK; the Remark-4 joint-space network,
``--joint-weights``); ``ruckig``: the reference, a Controller whose joint-space planner is replaced by IK (the same
minimax solution as T_lb; for the moving target the solution nearest the planned posture) + a Ruckig joint-space
trajectory (25 °/s, 200 °/s², 2000 °/s³; :class:`RuckigPlanner`), then the same safety layer, driver and arm.
"""

from __future__ import annotations

import argparse
import dataclasses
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

from jamesd.config import Config, RobotConfig
from jamesd.model.fk import ClosedFormArm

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
METHODS = ("jamesd", "ik", "cartesian", "joint", "ruckig")
DEFAULT_METHODS = METHODS
SETTLE_S = 0.2  # simulated seconds of holding after the bring-up, before the first target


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
# Methods: every one runs through jamesd.sim, the whole --virtual path on simulated time


def method_config(method: str, joint_weights: Path | None = None) -> Config:
    """The configuration a method runs with: the default one, with ``planner.kind`` set for the named kinds
    (``ruckig`` runs a controller of kind ``ik`` whose planner the benchmark replaces)."""
    cfg = Config()
    kind = {"cartesian": "cartesian", "joint": "joint", "ik": "ik", "ruckig": "ik"}.get(method)
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
    if kind is None:  # "jamesd": the default configuration as shipped
        return cfg
    planner = dataclasses.replace(cfg.planner, kind=kind)
    if kind == "joint" and joint_weights is not None:
        planner = dataclasses.replace(planner, joint_weights=str(joint_weights))
    return dataclasses.replace(cfg, planner=planner)


class RuckigPlanner:
    """The reference, IK + Ruckig: a planner for the Controller's joint-space slot (the ``ik`` kind's interface:
    ``reset(q)``, ``step(q, target, target_velocity, dt) -> qd``, ``q_plan``, ``v_plan``).

    A new target gets an IK solution (``ik(q_from, target)``: for the reaches, the same minimax solution as T_lb;
    for the moving target, the solution nearest the planned posture); Ruckig plans to it from its own state every
    tick (25 °/s, 200 °/s², 2000 °/s³); the command is Ruckig's velocity plus the same feedback on the planned minus
    the measured posture as the ``ik`` planner's (``planner.ik_feedback``), so that both make up the boards' lag
    the same way. The target's velocity is not used (Ruckig streams to a still goal).
    """

    def __init__(self, ik: Callable[[np.ndarray, np.ndarray], np.ndarray], period_s: float, feedback: float) -> None:
        from ruckig import InputParameter, OutputParameter, Ruckig

        self.otg = Ruckig(4, period_s)
        self.inp = InputParameter(4)
        self.out = OutputParameter(4)
        self.inp.max_velocity = [QD_MAX] * 4
        self.inp.max_acceleration = [math.radians(RUCKIG_ACC_DEG_S2)] * 4
        self.inp.max_jerk = [math.radians(RUCKIG_JERK_DEG_S3)] * 4
        self.ik = ik
        self.feedback = feedback
        self.q_plan = np.zeros(4)
        self.v_plan = np.zeros(4)
        self.planner_steps = 0
        self._last: np.ndarray | None = None

    def reset(self, q: np.ndarray) -> None:
        self.inp.current_position = q.tolist()
        self.inp.current_velocity = [0.0] * 4
        self.inp.current_acceleration = [0.0] * 4
        self.inp.target_position = q.tolist()
        self.inp.target_velocity = [0.0] * 4
        self.q_plan[:] = q
        self.v_plan[:] = 0.0
        self._last = None

    def step(self, q: np.ndarray, target: np.ndarray, target_velocity: np.ndarray, dt: float) -> np.ndarray:
        if self._last is None or not np.array_equal(target, self._last):
            self._last = target.copy()
            self.inp.target_position = self.ik(np.array(self.inp.target_position), target).tolist()
        e = self.q_plan - q
        self.otg.update(self.inp, self.out)
        self.out.pass_to_input(self.inp)
        self.q_plan[:] = self.out.new_position
        self.v_plan[:] = self.out.new_velocity
        self.planner_steps += 1
        cmd = self.v_plan + self.feedback * e
        peak = float(np.abs(cmd).max())
        return cmd * (QD_MAX / peak) if peak > QD_MAX else cmd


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
                             duration_s: float, *, ik: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                             joint_weights: Path | None = None, stamped: bool = True) -> Trace:
    """Run a method from posture q0 (at rest) for duration_s, the target given by target_at(t).

    Every method runs through the REAL CONTROL PATH: :class:`jamesd.sim.Simulation`, the whole ``jamesd
    --virtual`` path in one process on simulated time (target payload → Controller → CAN frames → emulated
    firmware and MuJoCo arm → feedback), the emulator started at q0, with :func:`method_config`'s configuration
    (``ruckig``: the Controller's planner replaced by :class:`RuckigPlanner`, ``ik`` giving its goal postures).
    The trace starts after the bring-up and SETTLE_S of holding, at the posture measured then
    (``extra["q_start"]``); its commands are the state's ``qd_cmd``. The "vision" publishes each new sample of
    target_at once, with its time as ``stamp`` when ``stamped``.
    """
    from jamesd.sim import Simulation

    cfg = method_config(method, joint_weights)
    with Simulation(cfg, emulator_options={"start_q_deg": tuple(np.degrees(q0).tolist())}) as sim:
        ctl = sim.controller
        if method == "ruckig":
            if ik is None:
                raise ValueError("the ruckig method needs an IK function")
            ctl.planner = RuckigPlanner(ik, sim.period_s, cfg.planner.ik_feedback)
        sim.run(SETTLE_S)
        n = round(duration_s / sim.period_s)
        q = np.empty((n + 1, 4))
        qd = np.empty((n, 4))
        tg = np.empty((n + 1, 3))
        q[0] = np.radians(sim.state["q"])
        last: np.ndarray | None = None
        for k in range(n):
            t_k = k * sim.period_s
            tg[k] = target_at(t_k)
            if last is None or not np.array_equal(tg[k], last):  # the vision publishes each new sample once
                sim.target(tg[k].tolist(), stamp=sample_time(t_k) if stamped else None)
                last = tg[k].copy()
            sim.step()
            st = sim.state
            qd[k] = np.radians(st["qd_cmd"])
            q[k + 1] = np.radians(st["q"])
        tg[n] = target_at(n * sim.period_s)
        extra = {"q_start": q[0], "path": "jamesd.sim", "kind": ctl.kind,
                 "safety_saturated_share": ctl.safety.n_saturated / max(1, ctl.safety.n_calls),
                 "safety_limited_share": ctl.safety.n_limited / max(1, ctl.safety.n_calls)}
        if ctl.kind == "cartesian":
            extra["resyncs"] = ctl.planner.resyncs
    t = np.arange(n + 1) * sim.period_s
    return Trace(t, q, qd, ARM.fk(q), tg, extra)


def sample_time(t: float, hz: float = VISION_HZ) -> float:
    """The time (s) of the vision sample shown at loop time t: the stamp the vision puts on it."""
    return math.floor(t * hz + 1e-9) / hz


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
    u = (target - tr.x[0]) / straight if straight > 0 else np.zeros(3)
    overshoot = float(max(0.0, ((tr.x - target) @ u).max()))  # how far the hand passes the target (m)
    return {"T_lb_s": T_lb, "arrival_s": t_arr, "ratio": t_arr / T_lb if T_lb > 0 else math.nan,
            "overshoot_mm": overshoot * 1e3,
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


def reversals(qd: np.ndarray, period_s: float = PERIOD_S, ignore_deg_s: float = CHATTER_DEG_S) -> tuple[int, float]:
    """(sign changes summed over joints, the shortest time between two sign changes of one joint (s; inf with
    fewer than two)) of commanded velocities [T, 4] (rad/s), ignoring |v| < ignore."""
    total, shortest = 0, math.inf
    for j in range(qd.shape[1]):
        idx = np.nonzero(np.abs(qd[:, j]) >= math.radians(ignore_deg_s))[0]
        flips = idx[1:][np.diff(np.sign(qd[idx, j])) != 0]
        total += len(flips)
        if len(flips) > 1:
            shortest = min(shortest, float(np.diff(flips).min()) * period_s)
    return total, shortest


def ideal_reversals(path: Callable[[float], np.ndarray], q0: np.ndarray, t: np.ndarray) -> tuple[int, float]:
    """:func:`reversals` of the joint motion that follows the true path exactly (nearest IK solution along it, from
    q0): the sign changes the target's own motion asks for."""
    q = np.empty((len(t), 4))
    qi = q0
    for k, tk in enumerate(t):
        qi = q[k] = nearest_ik(qi, path(tk))
    return reversals(np.diff(q, axis=0) / PERIOD_S)


def tracking_metrics(tr: Trace, path: Callable[[float], np.ndarray],
                     ideal: tuple[int, float] | None = None) -> dict[str, Any]:
    """RMS and max of the hand-to-true-target distance after TRACK_SKIP_S, the best-explaining lag, and the
    velocity reversals after TRACK_SKIP_S (with ``ideal``: those of the exact joint motion, for comparison)."""
    keep = tr.t >= TRACK_SKIP_S
    true = np.array([path(t) for t in tr.t])
    d = np.linalg.norm(tr.x - true, axis=1)[keep]
    lags = np.arange(0.0, 2.0 + 1e-9, 0.01)
    rms_at = [float(np.sqrt(np.mean(np.sum((tr.x[keep] - np.array([path(t - L) for t in tr.t[keep]])) ** 2,
                                              axis=1)))) for L in lags]
    jerk = np.diff(tr.qd, n=2, axis=0) / PERIOD_S ** 2
    rev = reversals(tr.qd[keep[:-1]])
    return {"rms_mm": float(np.sqrt(np.mean(d * d)) * 1e3), "max_mm": float(d.max() * 1e3),
            "lag_s": float(lags[int(np.argmin(rms_at))]), "rms_at_lag_mm": float(min(rms_at) * 1e3),
            "peak_qd_deg_s": float(np.degrees(np.abs(tr.qd).max())),
            "peak_jerk_deg_s3": float(np.degrees(np.abs(jerk).max())),
            "sign_changes_after_skip": sign_changes(tr.qd[keep[:-1]]),
            "reversals": rev[0], "shortest_reversal_interval_s": rev[1],
            "ideal_reversals": None if ideal is None else ideal[0],
            "ideal_shortest_reversal_interval_s": None if ideal is None else ideal[1],
            **{f"violation_{k}": v for k, v in violations(tr).items()}}


def nearest_ik(q_near: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The IK solution found from q_near (bounded least squares; the nearest point if the target is out of
    reach)."""
    r = least_squares(lambda q: ARM.fk(q) - target, np.clip(q_near, ARM.q_min, ARM.q_max),
                      jac=lambda q: ARM.fk_jac(q)[1], bounds=(ARM.q_min, ARM.q_max), xtol=1e-12, ftol=1e-12)
    return r.x


# ---------------------------------------------------------------------------------------------------------------


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    r = np.array([x["ratio"] for x in rows])
    fe = np.array([x["final_error_mm"] for x in rows])
    return {"n": len(rows), "arrived": int(np.sum(np.isfinite(r))), "ratio_median": float(np.median(r)),
            "ratio_max": float(np.max(r)), "ratio_min": float(np.min(r)),
            "final_error_mm_median": float(np.median(fe)), "final_error_mm_max": float(fe.max()),
            "overshoot_mm_max": float(max(x["overshoot_mm"] for x in rows)),
            "peak_qd_deg_s": float(max(max(x["peak_qd_deg_s"]) for x in rows)),
            "path_ratio_median": float(np.median([x["path_ratio"] for x in rows])),
            "at_speed_share_median": float(np.median([x["at_speed_share"] for x in rows])),
            "peak_jerk_deg_s3_median": float(np.median([x["peak_jerk_deg_s3"] for x in rows])),
            "sign_changes_max": int(max(x["sign_changes"] for x in rows)),
            "reaches_with_chatter": int(sum(x["sign_changes"] > 1 for x in rows)),
            "violations": int(sum(x["violation_speed"] or x["violation_limits"] for x in rows)),
            "safety_saturated_share_mean": float(np.mean([x["diagnostics"].get("safety_saturated_share", 0.0)
                                                          for x in rows])),
            "safety_limited_share_mean": float(np.mean([x["diagnostics"].get("safety_limited_share", 0.0)
                                                        for x in rows]))}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reaches", type=int, default=20, help="random reaches (default 20)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the reaches (default 1)")
    ap.add_argument("--posture-margin", type=float, default=10.0, help="postures this far inside Table I (deg)")
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS), help=f"comma-separated, of {', '.join(METHODS)}")
    ap.add_argument("--joint-weights", type=Path, default=None, help="joint planner weights file (default: packaged)")
    ap.add_argument("--track-seconds", type=float, default=30.0, help="moving-target run length (s)")
    ap.add_argument("--no-track", action="store_true", help="skip the moving target")
    ap.add_argument("--unstamped", action="store_true", help="the vision's targets carry no stamp")
    ap.add_argument("--json", type=Path, help="result file (default benchmarks/results/reach.json)")
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r} (known: {', '.join(METHODS)})")
    if args.joint_weights is not None and not args.joint_weights.exists():
        ap.error(f"--joint-weights {args.joint_weights}: no such file")
    before = machine_info()
    t_start = time.monotonic()
    stamped = not args.unstamped
    reaches = sample_reaches(args.reaches, args.seed, args.posture_margin)
    rng = np.random.default_rng([args.seed, 2])
    lbs = [minimax_ik(r.q0, r.target, rng, extra_starts=(r.q_goal,)) for r in reaches]
    per: dict[str, list[dict[str, Any]]] = {m: [] for m in methods}
    for r, (T_lb, q_star) in zip(reaches, lbs, strict=True):
        duration = 2.5 * T_lb + 2.0
        for m in methods:
            tr = run_through_control_path(m, r.q0, lambda t, g=r.target: g, duration,
                                          ik=lambda q, g, qs=q_star: qs, joint_weights=args.joint_weights,
                                          stamped=stamped)
            # the arm settles a little away from q0 during the bring-up: T_lb from where the reach starts
            lb = minimax_ik(tr.q[0], r.target, rng, extra_starts=(q_star, r.q_goal))[0]
            diag = {k: v for k, v in tr.extra.items() if k not in ("q_start", "path")}
            per[m].append({"distance_m": r.distance, "path": tr.extra["path"], **reach_metrics(tr, r.target, lb),
                           "diagnostics": diag})
    summary = {m: _summary(rows) for m, rows in per.items()}
    default_kind = Config().planner.kind
    print(f"Reaches: {args.reaches} random, 0.10-0.30 m, postures {args.posture_margin:g} deg inside Table I, "
          f"seed {args.seed}, 10 ms ticks, every row through jamesd.sim (the whole --virtual path on simulated "
          f"time); jamesd = the default configuration (planner.kind = {default_kind})")
    print(format_table(
        ["method", "arrived", "time/T_lb median", "max", "min", "final err median (mm)", "max", "overshoot max (mm)",
         "peak |qd| (deg/s)", "at 25 deg/s", "path ratio", "peak jerk median (deg/s^3)", "sign chg max",
         "chatter reaches", "violations", "safety scaled/clamped"],
        [[m, f"{s['arrived']}/{s['n']}", f"{s['ratio_median']:.3f}", f"{s['ratio_max']:.3f}",
          f"{s['ratio_min']:.3f}", f"{s['final_error_mm_median']:.2f}", f"{s['final_error_mm_max']:.2f}",
          f"{s['overshoot_mm_max']:.1f}", f"{s['peak_qd_deg_s']:.1f}", f"{s['at_speed_share_median']:.2f}",
          f"{s['path_ratio_median']:.2f}", f"{s['peak_jerk_deg_s3_median']:.0f}", s["sign_changes_max"],
          s["reaches_with_chatter"], s["violations"],
          f"{s['safety_saturated_share_mean']:.2f}/{s['safety_limited_share_mean']:.2f}"]
         for m, s in summary.items()]))
    results: dict[str, Any] = {"loop": {m: "jamesd.sim" for m in methods}, "period_s": PERIOD_S,
                               "default_planner_kind": default_kind, "stamped": stamped,
                               "reaches": [{"q0_deg": np.degrees(r.q0).tolist(), "target_m": r.target.tolist(),
                                            "distance_m": r.distance, "T_lb_s": T, "q_star_deg":
                                            np.degrees(qs).tolist()} for r, (T, qs) in zip(reaches, lbs,
                                                                                           strict=True)],
                               "per_reach": per, "summary": summary}
    if not args.no_track:
        q_c = np.radians(ROBOT.start_q_deg)
        path = lissajous(ARM.fk(q_c))
        seen = vision(path)
        n_track = round(args.track_seconds / PERIOD_S)
        t_track = np.arange(n_track + 1) * PERIOD_S
        keep = t_track[t_track >= TRACK_SKIP_S]
        ideal = ideal_reversals(path, nearest_ik(q_c, path(keep[0])), keep)
        track: dict[str, Any] = {}
        for m in methods:
            tr = run_through_control_path(m, q_c, seen, args.track_seconds, ik=nearest_ik,
                                          joint_weights=args.joint_weights, stamped=stamped)
            track[m] = tracking_metrics(tr, path, ideal)
        print(f"\nMoving target: Lissajous {LISSAJOUS_AMP_M} m, {LISSAJOUS_HZ} Hz around the hand at "
              f"start_q_deg {list(ROBOT.start_q_deg)}, vision {VISION_HZ:g} Hz{' stamped' if stamped else ''}, "
              f"{args.track_seconds:g} s, figures after {TRACK_SKIP_S:g} s, every row through jamesd.sim; the "
              f"exact joint motion along the true path reverses {ideal[0]} times, at least "
              f"{ideal[1]:.2f} s apart")
        print(format_table(["method", "RMS (mm)", "max (mm)", "lag (s)", "RMS at lag (mm)", "peak |qd| (deg/s)",
                            "peak jerk (deg/s^3)", "reversals", "shortest interval (s)", "violations"],
                           [[m, f"{s['rms_mm']:.1f}", f"{s['max_mm']:.1f}", f"{s['lag_s']:.2f}",
                             f"{s['rms_at_lag_mm']:.1f}", f"{s['peak_qd_deg_s']:.1f}", f"{s['peak_jerk_deg_s3']:.0f}",
                             s["reversals"], f"{s['shortest_reversal_interval_s']:.2f}",
                             int(s["violation_speed"] or s["violation_limits"])]
                            for m, s in track.items()]))
        results["tracking"] = track
    results["seconds"] = round(time.monotonic() - t_start, 1)
    path_out = write_json("reach", results, args.json, machine_before=before)
    print(machine_line(before))
    print(f"wrote {path_out} ({results['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
