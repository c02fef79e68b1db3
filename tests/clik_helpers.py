"""Shared helpers for the CLIK/safety/IK tests: James's arm kinematics in radians, a 7-joint serial chain, and a
pure-kinematic closed loop."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

from jamesd.config import CLIKConfig, RobotConfig, SafetyConfig
from jamesd.control.clik import CLIK
from jamesd.control.kinematics import ArmKinematics
from jamesd.control.safety import SafetyLayer

ROBOT = RobotConfig()
Q_MIN = np.radians(ROBOT.q_min)
Q_MAX = np.radians(ROBOT.q_max)
Q_START = np.radians(ROBOT.start_q_deg)
QD_MAX = np.radians(SafetyConfig().qd_max_deg_s)


def arm() -> ArmKinematics:
    """James's arm kinematics, as the daemon builds it."""
    return ArmKinematics()


class Kinematics(Protocol):
    def fk(self, q: np.ndarray) -> np.ndarray: ...

    def fk_jac(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class SerialChain:
    """A chain of revolute joints built in Pinocchio from its geometry, with the two calls of ``ArmKinematics``.

    Joint i sits at ``offsets[i]`` (m) from joint i − 1 and turns about ``axes[i]``, both in the frame of joint
    i − 1 after its rotation; the hand is ``tip`` (m) from the last joint. ``fk(q) -> x [3]`` (m) and
    ``fk_jac(q) -> (x [3], J [3, n])`` (m/rad, world-aligned), new arrays.
    """

    def __init__(self, axes: Sequence[Sequence[float]], offsets: Sequence[Sequence[float]],
                 tip: Sequence[float], q_min_deg: Sequence[float], q_max_deg: Sequence[float]) -> None:
        self.model = pin.Model()
        parent = 0
        for i, (axis, offset) in enumerate(zip(axes, offsets, strict=True)):
            a = np.asarray(axis, dtype=float)
            parent = self.model.addJoint(parent, pin.JointModelRevoluteUnaligned(a / np.linalg.norm(a)),
                                         pin.SE3(np.eye(3), np.asarray(offset, dtype=float)), f"j{i}")
        self._fid = self.model.addFrame(pin.Frame("hand", parent, pin.SE3(np.eye(3), np.asarray(tip, dtype=float)),
                                                  pin.FrameType.OP_FRAME))
        self._data = self.model.createData()
        self.q_min = np.radians(q_min_deg)
        self.q_max = np.radians(q_max_deg)
        self.n = self.model.nq

    def fk_jac(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J = pin.computeFrameJacobian(self.model, self._data, np.asarray(q, dtype=float), self._fid,
                                     pin.LOCAL_WORLD_ALIGNED)
        return self._data.oMf[self._fid].translation.copy(), J[:3].copy()

    def fk(self, q: np.ndarray) -> np.ndarray:
        pin.forwardKinematics(self.model, self._data, np.asarray(q, dtype=float))
        pin.updateFramePlacement(self.model, self._data, self._fid)
        return self._data.oMf[self._fid].translation.copy()


def arm7() -> SerialChain:
    """A 7-joint arm shaped like iCub's (3 shoulder joints meeting at one point, elbow, 3 wrist joints; upper arm
    0.15 m, forearm 0.137 m, hand 0.06 m) with iCub-like joint ranges (deg)."""
    return SerialChain(
        axes=[(0, 1, 0), (1, 0, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1), (1, 0, 0), (0, 1, 0)],
        offsets=[(0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, -0.15), (0, 0, 0), (0, 0, -0.137), (0, 0, 0)],
        tip=(0, 0, -0.06),
        q_min_deg=[-95.0, 0.0, -37.0, 15.5, -60.0, -80.0, -20.0],
        q_max_deg=[10.0, 160.8, 80.0, 106.0, 60.0, 25.0, 25.0],
    )


@dataclass
class Trace:
    """A closed-loop run sampled every tick."""

    t: np.ndarray  # (N,) s
    q: np.ndarray  # (N, n) rad, before the tick's command is applied
    x: np.ndarray  # (N, 3) m, measured hand position
    x_ref: np.ndarray  # (N, 3) m
    qdot: np.ndarray  # (N, n) rad/s, safe command
    saturated: np.ndarray  # (N,) bool
    integral: np.ndarray  # (N, 3) m·s after the tick
    k2: np.ndarray  # (N,) m²/rad²


Reference = Callable[[float], tuple[np.ndarray, np.ndarray]]


def closed_loop(reference: Reference, duration_s: float, *, dt: float = 0.01, q0: np.ndarray | None = None,
                cfg: CLIKConfig | None = None, kin: Kinematics | None = None, use_bounds: bool = True,
                q_min: np.ndarray = Q_MIN, q_max: np.ndarray = Q_MAX) -> Trace:
    """Integrate q with the safe command of the CLIK + safety chain (pure kinematics, explicit Euler at dt)."""
    kin = kin or arm()
    clik = CLIK(cfg or CLIKConfig(), q_min, q_max)
    safety = SafetyLayer(SafetyConfig(), q_min, q_max)
    q = (Q_START if q0 is None else np.asarray(q0, dtype=float)).copy()
    n, m = round(duration_s / dt), len(q_min)
    tr = Trace(np.arange(n) * dt, np.zeros((n, m)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, m)),
               np.zeros(n, dtype=bool), np.zeros((n, 3)), np.zeros(n))
    saturated = False
    for k in range(n):
        x_ref, xd_ref = reference(k * dt)
        x, J = kin.fk_jac(q)
        bounds = safety.bounds(q, dt) if use_bounds else None
        qdot = clik.step(x_ref, xd_ref, x, J, q, dt, saturated, bounds)
        res = safety.apply(q, qdot, dt)
        saturated = res.saturated
        tr.q[k], tr.x[k], tr.x_ref[k], tr.qdot[k] = q, x, x_ref, res.qdot
        tr.saturated[k], tr.integral[k], tr.k2[k] = saturated, clik.integral, clik.last_k2
        q = q + res.qdot * dt
    return tr


def bounded_solve(kin, q_min: np.ndarray, q_max: np.ndarray, target: np.ndarray, q0: np.ndarray):
    """Bounded least squares min |fk(q) − target|² over the joint box from q0 (scipy's trust-region reflective)."""
    return least_squares(lambda q: kin.fk(q) - target, np.clip(q0, q_min, q_max), jac=lambda q: kin.fk_jac(q)[1],
                         bounds=(q_min, q_max), xtol=1e-15, ftol=1e-15, gtol=1e-15)


def just_outside(kin, q_min: np.ndarray, q_max: np.ndarray, q_start: np.ndarray, direction: np.ndarray,
                  beyond_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Walk the hand from fk(q_start) along ``direction`` in 1 cm steps, following each point with a bounded
    least-squares solve warm-started from the last one, until it is out of reach (> 0.1 mm away). Returns the
    posture 3 cm before that point (where the arm would be when the target moves out) and the target
    ``beyond_m`` past it."""
    u = direction / np.linalg.norm(direction)
    x0, q, postures = kin.fk(q_start), q_start.copy(), []
    for k in range(1, 200):
        res = bounded_solve(kin, q_min, q_max, x0 + 0.01 * k * u, q)
        if math.sqrt(2.0 * res.cost) > 1e-4:
            return postures[-3], x0 + (0.01 * k + beyond_m) * u
        q = res.x
        postures.append(q)
    raise AssertionError("the ray never left the workspace")


def global_nearest(kin, q_min: np.ndarray, q_max: np.ndarray, target: np.ndarray,
                    q_extra: np.ndarray) -> tuple[np.ndarray, float]:
    """The nearest reachable point: the best of bounded least-squares solves from q_extra and 16 fixed postures."""
    starts = [q_extra, *np.random.default_rng(0).uniform(q_min, q_max, (16, len(q_min)))]
    best = min((bounded_solve(kin, q_min, q_max, target, q) for q in starts), key=lambda r: r.cost)
    return kin.fk(best.x), math.sqrt(2.0 * best.cost)
