"""The joint-space receding-horizon planner (the paper's Remark 4): joint-velocity commands straight from the
first stage network, through the arm's forward kinematics, without CLIK.

Weights file (``.npz``, ``np.load(path, allow_pickle=False)``; written by ``jamesd-train --preset joint-reach``):

* ``K`` [N, ν, 15], ``k`` [N, ν], ``C`` [N, 4, ν], ``b`` [N, 4]: the stage networks
  ``μ_i(z) = U·tanh(C_i·tanh(K_i·z + k_i) + b_i)`` on the features ``z = [q, v, e, J(q)ᵀe] ⊙ z_scale + z_shift``
  (q joint angles, rad; v the previous command, rad/s; e = g − x(q) the hand error toward the target g, m;
  J the hand Jacobian, m/rad);
* ``z_scale``, ``z_shift`` [15], scalars ``U`` (rad/s), ``dt`` (s);
* ``meta``: a JSON string with ``kind`` = ``"joint-rh"``, the preset (cost weights), the training record, the
  certificate, and ``arm``: the one arm these weights fit (name, URDF SHA-256, joint names, limits, model↔board
  sign/offset). :class:`JointPlanner` refuses a robot configuration that differs.

Online (:meth:`JointPlanner.step`): every planner step dt the network is evaluated on the measured q, the
previous step's command v and the target, giving the command u of the step; during the step's ticks the
commanded velocity ramps linearly from v to u (tick k of m commands v + (u − v)(k + ½)/m), which is the
trapezoid the network was trained with, and every command stays within ±U by construction.
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jamesd.config import RobotConfig
from jamesd.model import URDF_PATH
from jamesd.model.fk import N_JOINTS, ClosedFormArm

KIND = "joint-rh"
NZ = 3 * N_JOINTS + 3  # input features: q, v, hand error, Jᵀe
_ARRAYS = ("K", "k", "C", "b", "z_scale", "z_shift")
_SCALARS = ("U", "dt")
U_CEILING = math.radians(25.0)  # the arm's hard joint-speed limit (rad/s): no weights file may command more
ARM_TOLERANCE = 1e-9  # limits / offsets in the weights vs the configuration (deg)
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "joint_reach_rh.npz"  # James's left arm


class JointWeightsError(ValueError):
    """A joint-planner weights file is missing, malformed, or made for another arm; the message says which."""


@dataclass
class JointNetwork:
    """The stage networks of a joint-space planner (arrays float64, SI units); see the module docstring."""

    K: np.ndarray
    k: np.ndarray
    C: np.ndarray
    b: np.ndarray
    z_scale: np.ndarray
    z_shift: np.ndarray
    U: float
    dt: float
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def N(self) -> int:  # noqa: N802 (the paper's name)
        """Horizon (stage networks)."""
        return int(self.K.shape[0])

    @property
    def nu(self) -> int:
        """Hidden units per stage."""
        return int(self.K.shape[1])


def save(path: str | Path, *, meta: dict[str, Any], **arrays: Any) -> None:
    """Write a weights file from the arrays and scalars of the module docstring and the meta record."""
    payload = {name: np.asarray(arrays[name], dtype=float) for name in (*_ARRAYS, *_SCALARS)}
    np.savez(Path(path), **payload, N=np.int64(np.shape(arrays["K"])[0]),
             meta=np.array(json.dumps(meta, sort_keys=True)))


def load(path: str | Path) -> JointNetwork:
    """Load and validate a joint-planner weights file (:class:`JointWeightsError` names what is wrong)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [n for n in (*_ARRAYS, *_SCALARS, "meta") if n not in z.files]
            if missing:
                raise JointWeightsError(f"{path}: not a joint-planner weights file (missing {', '.join(missing)})")
            arr = {n: np.array(z[n], dtype=float) for n in (*_ARRAYS, *_SCALARS)}
            meta_s = str(z["meta"])
    except FileNotFoundError:
        raise JointWeightsError(f"{path}: no such weights file") from None
    except (OSError, ValueError, zipfile.BadZipFile, zlib.error, EOFError) as e:
        if isinstance(e, JointWeightsError):
            raise
        raise JointWeightsError(f"{path}: unreadable weights file ({e})") from None
    try:
        meta = json.loads(meta_s)
    except json.JSONDecodeError as e:
        raise JointWeightsError(f"{path}: meta is not JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("kind") != KIND:
        raise JointWeightsError(f"{path}: meta.kind is {meta.get('kind') if isinstance(meta, dict) else None!r}, "
                                f"not {KIND!r} (a Cartesian planner file goes to planner.weights)")
    K, k, C, b = arr["K"], arr["k"], arr["C"], arr["b"]
    if K.ndim != 3 or K.shape[2] != NZ:
        raise JointWeightsError(f"{path}: K has shape {K.shape}, expected [N, nu, {NZ}]")
    N, nu = K.shape[:2]
    for name, want in (("k", (N, nu)), ("C", (N, N_JOINTS, nu)), ("b", (N, N_JOINTS)), ("z_scale", (NZ,)),
                       ("z_shift", (NZ,))):
        if arr[name].shape != want:
            raise JointWeightsError(f"{path}: {name} has shape {arr[name].shape}, expected {list(want)}")
    for name, a in arr.items():
        if not np.all(np.isfinite(a)):
            raise JointWeightsError(f"{path}: {name} holds non-finite values")
    U, dt = (float(arr[n]) for n in _SCALARS)
    if not 0.0 < U <= U_CEILING * (1 + 1e-12):
        raise JointWeightsError(f"{path}: U = {math.degrees(U):g} deg/s, must be in (0, 25] deg/s")
    if not (dt > 0 and np.all(arr["z_scale"] > 0)):
        raise JointWeightsError(f"{path}: dt and z_scale must be > 0")
    if not isinstance(meta.get("arm"), dict):
        raise JointWeightsError(f"{path}: meta.arm is missing (which arm the weights fit)")
    return JointNetwork(K=K, k=k, C=C, b=b, z_scale=arr["z_scale"], z_shift=arr["z_shift"], U=U, dt=dt, meta=meta)


def check_arm(net: JointNetwork, robot: RobotConfig, urdf_path: str | Path | None = None) -> None:
    """Raise :class:`JointWeightsError` unless the weights were trained for this robot's arm.

    Compared: joint names, limits (Table I), model↔board sign and offset, and the URDF file's SHA-256.
    """
    arm = net.meta["arm"]
    names = [j.name for j in robot.joints]
    if arm.get("joints") != names:
        raise JointWeightsError(f"joint-planner weights are for joints {arm.get('joints')}, the robot has {names}")
    for key, have in (("q_min_deg", robot.q_min), ("q_max_deg", robot.q_max),
                      ("sign", [j.sign for j in robot.joints]), ("offset_deg", [j.offset for j in robot.joints])):
        want = arm.get(key)
        if want is None or len(want) != len(have) or any(abs(a - b) > ARM_TOLERANCE for a, b in zip(want, have,
                                                                                                   strict=True)):
            raise JointWeightsError(f"joint-planner weights were trained with {key} = {want}, the robot "
                                    f"configuration has {list(have)}: retrain for this arm "
                                    f"(jamesd-train --preset joint-reach)")
    path = Path(urdf_path or robot.urdf or URDF_PATH)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    if arm.get("urdf_sha256") != sha:
        raise JointWeightsError(f"joint-planner weights were trained on a URDF with SHA-256 "
                                f"{arm.get('urdf_sha256')}, {path} has {sha}: retrain for this arm")


def ticks_per_step(dt: float, period_s: float) -> int:
    """Loop ticks per planner step; JointWeightsError unless the period divides dt."""
    if not (math.isfinite(period_s) and period_s > 0):
        raise JointWeightsError(f"loop period must be > 0 s, not {period_s!r}")
    m = round(dt / period_s)
    if m < 1 or abs(m * period_s - dt) > 1e-9:
        raise JointWeightsError(f"the joint planner's step {dt * 1e3:g} ms is not a multiple of the loop period "
                                f"{period_s * 1e3:g} ms")
    return m


class JointPlanner:
    """The online joint-space planner: ``step(q, target) -> qd_ref`` once per loop tick (pure, no I/O).

    Args:
        net: validated weights (:func:`load`).
        period_s: loop period (s), must divide ``net.dt``.
        robot: the robot configuration; the weights must fit its arm (:func:`check_arm`).

    A target that is not finite is ignored (the last valid one is kept; with none yet, the planner holds the
    hand where it is, i.e. plans toward x(q)); a non-finite q gives a zero command and restarts the ramp.
    Counters: ``planner_steps``, ``bad_targets``.
    """

    def __init__(self, net: JointNetwork, period_s: float, robot: RobotConfig | None = None) -> None:
        robot = robot or RobotConfig()
        check_arm(net, robot)
        self.net = net
        self.arm = ClosedFormArm(robot)
        self.m = ticks_per_step(net.dt, period_s)
        self.period_s = float(period_s)
        nu = net.nu
        K0 = net.K[0]
        # z = [q, v, e, Jᵀe] ⊙ scale + shift, folded into the first layer: a1 = Ka @ [q, v, e, Jᵀe, 1]
        self._Ka = np.ascontiguousarray(np.hstack([K0 * net.z_scale, (K0 @ net.z_shift + net.k[0])[:, None]]))
        self._Cb = np.ascontiguousarray(np.hstack([net.C[0], net.b[0][:, None]]))
        self._zin = np.zeros(NZ + 1)
        self._zin[NZ] = 1.0
        self._h = np.ones(nu + 1)
        self._a2 = np.zeros(N_JOINTS)
        self.v = np.zeros(N_JOINTS)  # command at the end of the previous planner step (rad/s)
        self.u = np.zeros(N_JOINTS)  # command at the end of this planner step (rad/s)
        self.qd_ref = np.zeros(N_JOINTS)  # this tick's command (rad/s), the returned buffer
        self._tick = 0
        self._target: np.ndarray | None = None
        self.planner_steps = 0
        self.bad_targets = 0

    def reset(self, qd: np.ndarray | None = None) -> None:
        """Restart the ramp from the joint velocity ``qd`` (rad/s; default rest) at the next tick."""
        self.v[:] = 0.0 if qd is None else qd
        self.u[:] = self.v
        self._tick = 0

    def mu0(self, q: np.ndarray, v: np.ndarray, target: np.ndarray) -> np.ndarray:
        """μ_0(q, v, g) [4] (rad/s), written into ``self.u``."""
        z = self._zin
        x, J = self.arm.fk_jac(q)
        z[:N_JOINTS] = q
        z[N_JOINTS:2 * N_JOINTS] = v
        e = z[2 * N_JOINTS:2 * N_JOINTS + 3]
        np.subtract(target, x, out=e)
        np.dot(e, J, out=z[2 * N_JOINTS + 3:NZ])
        h = self._h[:-1]
        np.dot(self._Ka, z, out=h)
        np.tanh(h, out=h)
        np.dot(self._Cb, self._h, out=self._a2)
        np.tanh(self._a2, out=self._a2)
        np.multiply(self._a2, self.net.U, out=self.u)
        return self.u

    def step(self, q: np.ndarray, target: np.ndarray | None) -> np.ndarray:
        """This tick's joint-velocity command [4] (rad/s, |qd_j| ≤ U) from the measured q [4] (rad) and the
        newest target [3] (m, or None); the returned array is this object's buffer, overwritten next tick."""
        if target is not None:
            t = np.asarray(target, dtype=float)
            if t.shape == (3,) and np.all(np.isfinite(t)):
                self._target = t.copy()
            else:
                self.bad_targets += 1
        if not np.all(np.isfinite(q)):
            self.reset()
            self.qd_ref[:] = 0.0
            return self.qd_ref
        if self._tick == 0:
            self.v[:] = self.u
            goal = self._target if self._target is not None else self.arm.fk(q)
            self.mu0(q, self.v, goal)
            self.planner_steps += 1
        f = (self._tick + 0.5) / self.m
        np.multiply(self.u - self.v, f, out=self.qd_ref)
        self.qd_ref += self.v
        self._tick = (self._tick + 1) % self.m
        return self.qd_ref
