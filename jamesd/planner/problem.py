"""The finite-horizon reaching problem of the paper (sections III and V): presets, dynamics, cost.

Pure numpy, shared by the offline trainer (ERIM), the exact solver and the online planner. The contract:

* state ξ (6) = target minus hand, ordered ``[dx, dvx, dy, dvy, dz, dvz]`` (m, m/s); the target is assumed still
  over the horizon (certainty equivalence);
* control u (3) = Cartesian hand acceleration (m/s²), ``|u_j| <= U``;
* dynamics per axis, step dt: ``dp' = dp + dt·dv − ½·dt²·u``, ``dv' = dv − dt·u`` (ξ is target − hand, so a
  hand acceleration u lowers the error);
* cost ``J = Σ_{i=0}^{N-1} [Σ_j c(u_i^j) + ξ_{i+1}ᵀ V_{i+1} ξ_{i+1}]`` with V_1..V_{N-1} = diag(V), V_N = diag(VN)
  and eq. (11) ``c(u) = α[(1/β) ln(2 + e^{βu} + e^{−βu}) − (1/β) ln 4] = α(2/β)·logcosh(βu/2)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

NX = 6  # state dimension
NU = 3  # control dimension
POS = np.array([0, 2, 4])  # indices of the position errors in ξ
VEL = np.array([1, 3, 5])  # indices of the velocity errors in ξ


@dataclass(frozen=True)
class Preset:
    """One finite-horizon problem and its training distribution.

    Attributes:
        name: preset name.
        alpha, beta: control-cost weight and sharpness of eq. (11).
        V: running state weights (diagonal of V_1..V_{N-1}), order of ξ.
        VN: terminal state weights (diagonal of V_N).
        N: horizon (steps).
        nu: hidden units per stage network (ν).
        dt: planner step (s).
        U: control bound (m/s²).
        pos_range: half-width of the uniform initial position errors per axis (m).
        vel_range: half-width of the uniform initial velocity errors per axis (m/s).
    """

    name: str
    alpha: float = 0.01
    beta: float = 50.0
    V: tuple[float, ...] = (1.0, 80.0, 1.0, 80.0, 5.0, 10.0)
    VN: tuple[float, ...] = (40.0,) * 6
    N: int = 60
    nu: int = 40
    dt: float = 0.02
    U: float = 2.0
    pos_range: float = 0.6
    vel_range: float = 0.5
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def in_scale(self) -> np.ndarray:
        """Input normalisation of the networks: the sampling half-widths, order of ξ."""
        return np.array([self.pos_range, self.vel_range] * 3, dtype=float)

    def replace(self, **changes: object) -> Preset:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


PAPER = Preset(name="paper")

# The daemon's default. Same cost structure as the paper (log-cosh control cost + diagonal quadratic errors), same
# N, dt, ν and sampling ranges; only the weights and the bound differ. Under exact receding-horizon control the
# paper's weights (velocity errors weighed 80× the position errors at every one of the 60 steps, over a 1.2 s
# horizon) make moving cost more than it gains: the hand creeps at ~7 mm/s and closes ~7 % of a 0.30 m x/y
# distance in 3 s. `reach` weighs mainly the end of the horizon (VN, position 10× velocity), keeps a small running
# pull, and bounds the hand acceleration to 0.3 m/s², which shapes an accelerate-then-brake profile: a still
# target 0.30 m away (any direction) is within 1 cm after 2.2–2.3 s, ≤ 1.1 mm overshoot, peak hand speed
# 0.23 m/s (the analysis and the tables are in weights/README.md). Initial velocities are sampled in ±0.25 m/s, the
# speeds this closed loop and the arm (±25 °/s joints) actually reach: training concentrates where the planner
# runs, and the online planner's speed cap (vel_range + U·dt per axis) then bounds the reference speed.
REACH = Preset(
    name="reach",
    alpha=0.02,
    beta=50.0,
    V=(0.1, 0.01) * 3,
    VN=(500.0, 50.0) * 3,
    U=0.3,
    vel_range=0.25,
)

PRESETS: dict[str, Preset] = {"paper": PAPER, "reach": REACH}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; raises KeyError listing the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r} (known: {', '.join(sorted(PRESETS))})") from None


# --------------------------------------------------------------------------------------------------------------
# Dynamics (batched: leading axes are samples)

def step_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A (6×6), B (6×3) of ``ξ' = A ξ + B u`` for the double integrator with step dt (s)."""
    A = np.eye(NX)
    B = np.zeros((NX, NU))
    for j in range(3):
        p, v = POS[j], VEL[j]
        A[p, v] = dt
        B[p, j] = -0.5 * dt * dt
        B[v, j] = -dt
    return A, B


def step(xi: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One step of the dynamics; xi [..., 6] (m, m/s), u [..., 3] (m/s²) -> xi' [..., 6]."""
    out = np.array(xi, dtype=float, copy=True)
    dp = xi[..., POS]
    dv = xi[..., VEL]
    out[..., POS] = dp + dt * dv - 0.5 * dt * dt * u
    out[..., VEL] = dv - dt * u
    return out


# --------------------------------------------------------------------------------------------------------------
# Cost

def logcosh(x: np.ndarray) -> np.ndarray:
    """log(cosh(x)), accurate to rounding for all x: no overflow for large |x| (``|x| + log1p(e^{−2|x|}) − ln 2``)
    and no cancellation for small |x| (``log1p(2 sinh²(x/2))``)."""
    ax = np.abs(np.asarray(x, dtype=float))
    small = np.minimum(ax, 1.0)
    return np.where(ax < 1.0, np.log1p(2.0 * np.sinh(0.5 * small) ** 2), ax + np.log1p(np.exp(-2.0 * ax)) - np.log(2.0))


def control_cost(u: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """Eq. (11) summed over the last axis: Σ_j α(2/β)·logcosh(β u_j / 2)."""
    return (alpha * 2.0 / beta) * logcosh(0.5 * beta * np.asarray(u)).sum(axis=-1)


def control_cost_grad(u: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """d c / d u elementwise: α·tanh(β u / 2)."""
    return alpha * np.tanh(0.5 * beta * np.asarray(u))


def state_weights(p: Preset) -> np.ndarray:
    """Per-stage diagonal weights W [N, 6]: W[i] weighs ξ_{i+1} (V for i < N-1, VN for the last)."""
    W = np.tile(np.asarray(p.V, dtype=float), (p.N, 1))
    W[-1] = np.asarray(p.VN, dtype=float)
    return W


def trajectory_cost(xi0: np.ndarray, u: np.ndarray, p: Preset) -> np.ndarray:
    """Cost J of control sequences u [..., N, 3] from xi0 [..., 6]; returns [...]."""
    W = state_weights(p)
    xi = np.asarray(xi0, dtype=float)
    J = np.zeros(xi.shape[:-1])
    for i in range(p.N):
        ui = u[..., i, :]
        xi = step(xi, ui, p.dt)
        J = J + control_cost(ui, p.alpha, p.beta) + (W[i] * xi * xi).sum(axis=-1)
    return J


def sample_states(rng: np.random.Generator, n: int, p: Preset) -> np.ndarray:
    """n initial states, uniform with positions in ±pos_range (m) and velocities in ±vel_range (m/s)."""
    return rng.uniform(-1.0, 1.0, size=(n, NX)) * p.in_scale
