"""The Extended Ritz Method (paper section III-C): offline training of the N stage networks of eq. (4).

The N networks are unrolled in time with the dynamics (the *chain*, Fig. 3); the expected cost over random
initial states is minimised by stochastic gradient. The gradient of the mini-batch cost comes from the paper's
backward recursion (for i = N-1, ..., 0, with λ_i = ∂J/∂ξ_i):

    ∂J/∂u_i = ∂c/∂u_i + λ_{i+1} ∂f/∂u_i
    λ_i     = ∂h/∂ξ_i + λ_{i+1} ∂f/∂ξ_i + ∂J/∂u_i ∂μ_i/∂ξ_i,     λ_N = ∂h_N/∂ξ_N,

hand-written in numpy and vectorised over the mini-batch; ∂J/∂w_i = ∂J/∂u_i ∂μ_i/∂w_i is then formed for all
stages at once. Optimisers: the paper's SGD with momentum, eq. (5), and Adam; step sizes decay exponentially from
``lr`` to ``lr_final``. Initialisation: the paper's Nguyen–Widrow-style rule, applied per layer.

Parallel training (``workers`` > 1) runs local SGD: each worker process trains on its own random states and every
``sync_every`` steps the workers average their parameters and optimiser moments through shared memory. At this
problem size (ν = 40, mini-batch 50) one step is dominated by numpy's per-call overhead, so splitting one
mini-batch between processes would not be faster; parameter averaging keeps the small batches that converge well.

The parameters of all stages live in one flat float64 vector; :func:`unpack` gives the K, k, C, b views.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from scipy.special import expit as _expit  # the logistic ufunc σ(x) = 1/(1 + e^{-x})
from scipy.stats import qmc
from threadpoolctl import threadpool_limits

import jamesd
from jamesd.planner import network
from jamesd.planner.problem import NU, NX, Preset, sample_states, state_weights, step_matrices

# --------------------------------------------------------------------------------------------------------------
# Parameters


def n_params(N: int, nu: int) -> int:
    """Number of trainable parameters of the chain: N·[(6+1)ν + 3(ν+1)]."""
    return N * ((NX + 1) * nu + NU * (nu + 1))


def unpack(theta: np.ndarray, N: int, nu: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Views K [N,ν,6], k [N,ν], C [N,3,ν], b [N,3] into a flat parameter (or gradient) vector."""
    o1 = N * nu * NX  # offsets with Python ints: called a few times per training step
    o2 = o1 + N * nu
    o3 = o2 + N * NU * nu
    o4 = o3 + N * NU
    return (theta[:o1].reshape(N, nu, NX), theta[o1:o2].reshape(N, nu),
            theta[o2:o3].reshape(N, NU, nu), theta[o3:o4].reshape(N, NU))


def init_params(N: int, nu: int, rng: np.random.Generator) -> np.ndarray:
    """The paper's Nguyen–Widrow-style initialisation, per layer: b = rand(0.7·ν^(1/n)), w = rand((0.7/n)·ν^(1/n)).

    ``rand(a)`` is uniform in [-a, a]; for the hidden layer n = 6 inputs and ν hidden units, for the output layer
    n = ν inputs and 3 outputs (the inputs are normalised by ``in_scale``, so the rule sees unit ranges).
    """
    theta = np.empty(n_params(N, nu))
    K, k, C, b = unpack(theta, N, nu)
    g_h = nu ** (1.0 / NX)
    K[...] = rng.uniform(-1.0, 1.0, K.shape) * (0.7 / NX) * g_h
    k[...] = rng.uniform(-1.0, 1.0, k.shape) * 0.7 * g_h
    g_o = NU ** (1.0 / nu)
    C[...] = rng.uniform(-1.0, 1.0, C.shape) * (0.7 / nu) * g_o
    b[...] = rng.uniform(-1.0, 1.0, b.shape) * 0.7 * g_o
    return theta


# --------------------------------------------------------------------------------------------------------------
# The chain: forward unrolling and the backward recursion


class Chain:
    """The N stage networks unrolled with the dynamics for a mini-batch of B initial states (preallocated).

    ``loss_grad(theta, xi0, grad)`` runs the forward phase and the backward recursion and writes ∂J̄/∂θ (J̄ = the
    batch-mean cost) into ``grad``; buffers are reused between calls, so one Chain serves one batch size.

    Speed: one step is a few small numpy calls per stage, so call overhead and exp set its time. The buffers are
    feature-major (``[features, B]`` per stage), so every per-stage operand is a block of contiguous rows (BLAS and
    the ufuncs run on contiguous memory). tanh is evaluated as ``tanh(a) = 2σ(2a) − 1`` with the logistic
    σ(z) = 1/(1 + e^{−z}) (numpy's float64 tanh is not vectorised on this class of CPU and costs ~3× more than
    exp), and the biases, the factors 2 and the affine map from σ to tanh are folded into augmented weight
    matrices, so a stage's forward pass is product, σ, product, σ, dynamics; the backward recursion is four calls
    per stage (see :meth:`loss_grad`). ``dtype=float32`` runs the chain in single precision (parameters, optimiser
    and gradients stay float64): ~1.15× faster here (3.5 vs 4.0 ms per step).

    Per-stage rows of ``R[i]`` (stage i's forward values, B columns):
    ``[s2_i (3) | 1 | ξ_i (6) | s1_i (ν) | 1]`` with s1 = σ(2 a1) = (1 + h)/2 of the hidden layer
    (a1 = K ξ/s + k, h = tanh a1) and s2 = σ(2 a2) = (1 + t)/2 of the output layer (a2 = C h + b, u = U t).
    """

    def __init__(self, p: Preset, batch: int, dtype: type = np.float64) -> None:
        self.p = p
        self.dtype = dt = np.dtype(dtype)
        self.B = B = int(batch)
        N, nu = p.N, p.nu
        self._rows = (slice(0, NU), NU, slice(NU + 1, NU + 1 + NX), slice(NU + 1 + NX, NU + 1 + NX + nu))
        A, Bm = step_matrices(p.dt)
        UB = p.U * Bm  # [6, 3]: ∂ξ_{i+1}/∂t_i
        self.inv_scale = 1.0 / p.in_scale
        W = state_weights(p)
        self.W = W.astype(dt)  # [N, 6]: W[i] weighs ξ_{i+1}
        # Forward (row blocks of R[i], see the class docstring):
        #   −2 a1_i = W1[i] @ R[i, 3:10]   ([1; ξ_i]),        W1[i] = −2 [k_i | K_i/s]
        #   −2 a2_i = W2[i] @ R[i, 10:]    ([s1_i; 1]),       W2[i] = −2 [2C_i | b_i − C_i 1]
        #   ξ_{i+1} = MT @ R[i, 0:10]      ([s2_i; 1; ξ_i]),  MT = [2 UB | −UB 1 | A]  (u = U(2 s2 − 1))
        # and σ(z) = 1 / (1 + exp(−z)) in place (exp(−z) = inf gives σ = 0 exactly).
        self.R = np.zeros(dtype=dt, shape=(N + 1, NU + 1 + NX + nu + 1, B))
        self.R[:, NU, :] = 1.0
        self.R[:, -1, :] = 1.0
        self.MT = np.hstack([2.0 * UB, -UB.sum(axis=1, keepdims=True), A]).astype(dt)  # [6, 10]
        self._W1 = np.zeros(dtype=dt, shape=(N, nu, 1 + NX))
        self._W2 = np.zeros(dtype=dt, shape=(N, NU, nu + 1))
        self._C = np.zeros(dtype=dt, shape=(N, NU, nu))  # C in the chain's dtype
        self.S1 = self.R[:N, NU + 1 + NX:NU + 1 + NX + nu, :]  # s1 of stages 0..N-1 (view [N, ν, B])
        self.S2 = self.R[:N, :NU, :]  # s2 of stages 0..N-1 (view [N, 3, B])
        # Backward: rows of LT[i] = [g_i (3) | λ_{i+1} (6) | ∂J/∂a1_i (ν) | ξ_i (6) | ∂c/∂t_{i−1} (3)] with
        # g_i = ∂J/∂t_i = UB^T λ_{i+1} + ∂c/∂t_i. One product G[i] @ LT[i, 3:] gives [g_{i−1}; λ_i], since
        # λ_i = A^T λ_{i+1} + (K_i/s)^T ∂J/∂a1_i + 2 W_{i−1} ξ_i (no state cost on ξ_0) and
        # g_{i−1} = UB^T λ_i + ∂c/∂t_{i−1}.
        o_da, o_xi, o_gt = NX, NX + nu, NX + nu + NX  # column offsets in G (rows of LT[i, 3:])
        self.LT = np.zeros(dtype=dt, shape=(N, NU + NX + nu + NX + NU, B))
        self.DA1 = self.LT[:, NU + NX:NU + NX + nu, :]  # ∂J/∂a1 (view [N, ν, B])
        self.G = np.zeros(dtype=dt, shape=(N, NU + NX, NX + nu + NX + NU))
        self.G[:, NU:, :NX] = A.T
        self.G[:, :NU, :NX] = UB.T @ A.T
        self.G[1:, :NU, o_gt:] = np.eye(NU)
        for i in range(1, N):
            self.G[i, NU:, o_xi:o_gt] = np.diag(2.0 * W[i - 1])
            self.G[i, :NU, o_xi:o_gt] = UB.T * (2.0 * W[i - 1])
        self._o_da = o_da
        self._KsUB = np.zeros(dtype=dt, shape=(N * nu, NU))  # rows (K_i/s) UB, for G[:, :3, o_da:o_xi]
        self.UBs = (self.inv_scale[:, None] * UB).astype(dt)  # diag(1/s) UB [6, 3]
        self.UBT = np.ascontiguousarray(UB.T, dtype=dt)  # [3, 6]
        self._C4T = np.zeros(dtype=dt, shape=(N, nu, NU))  # 4 C_i^T: tanh' = 1 − h² = 4 s1 (1 − s1)
        self.DA2 = np.zeros(dtype=dt, shape=(N, NU, B))  # ∂J/∂a2
        self.TT = np.zeros(dtype=dt, shape=(N, NU, B))  # output tanh t; u = U t (after cost() or backward)
        self._gT = np.zeros(dtype=dt, shape=(N, NU, B))  # ∂c/∂t
        self._dT = np.zeros(dtype=dt, shape=(N, NU, B))  # 1 − t²
        self._dH4 = np.zeros(dtype=dt, shape=(N, nu, B))  # s1 (1 − s1) = (1 − h²)/4
        self._lam = np.zeros(dtype=dt, shape=(NU + NX, B))  # [g_{−1} (unused) | λ_0]
        self._G1 = np.zeros(dtype=dt, shape=(N, nu, 1 + NX))  # ∂J/∂a1 [1; ξ]^T summed over the batch
        self._G2 = np.zeros(dtype=dt, shape=(N, NU, nu + 1))  # ∂J/∂a2 [s1; 1]^T summed over the batch
        self.X = self.R[:, NU + 1:NU + 1 + NX, :].transpose(0, 2, 1)  # ξ_0..ξ_N [N+1, B, 6] (view)
        self.T = self.TT.transpose(0, 2, 1)  # t [N, B, 3] (view; filled by cost() or loss_grad())
        self.lam0 = self._lam[NU:].T  # λ_0 = ∂J/∂ξ_0 per sample [B, 6] after loss_grad (view)
        # Per-stage views of the persistent buffers, built once (indexing costs ~0.2 µs a time in the stage loops).
        R, LT = self.R, self.LT
        self._fwd_views = [(self._W1[i], R[i, NU:NU + 1 + NX], R[i, NU + 1 + NX:NU + 1 + NX + nu], self._W2[i],
                            R[i, NU + 1 + NX:], R[i, :NU], R[i, :NU + 1 + NX], R[i + 1, NU + 1:NU + 1 + NX])
                           for i in range(N)]
        self._bwd_views = [(LT[i, :NU], self._dT[i], self.DA2[i], self._C4T[i], self.DA1[i], self._dH4[i],
                            self.G[i], LT[i, NU:], LT[i - 1, :NU + NX] if i > 0 else self._lam)
                           for i in range(N - 1, -1, -1)]

    def forward(self, theta: np.ndarray, xi0: np.ndarray) -> None:
        """Unroll the chain from xi0 [B, 6]; fills R (ξ_0..ξ_N and the activations)."""
        p = self.p
        nu = p.nu
        K, k, C, b = unpack(theta, p.N, nu)
        W1, W2 = self._W1, self._W2
        np.multiply(K, -2.0 * self.inv_scale, out=W1[:, :, 1:])
        np.multiply(k, -2.0, out=W1[:, :, 0])
        np.multiply(C, -4.0, out=W2[:, :, :nu])
        np.copyto(self._C, C, casting="same_kind")
        np.sum(self._C, axis=2, out=W2[:, :, nu])
        np.subtract(W2[:, :, nu], b, out=W2[:, :, nu])
        W2[:, :, nu] *= 2.0  # −2 (b − C 1)
        self.R[0, self._rows[2], :] = xi0.T
        MT = self.MT
        # np.dot: ~0.7 µs less call overhead than np.matmul on these 2-D blocks (outputs are C-contiguous rows).
        with np.errstate(over="ignore"):  # exp(−z) = inf gives σ(z) = 0 exactly
            for w1, one_xi, s1, w2, h1, s2, z, xi_next in self._fwd_views:
                np.dot(w1, one_xi, out=s1)
                np.exp(s1, out=s1)
                s1 += 1.0
                np.reciprocal(s1, out=s1)
                np.dot(w2, h1, out=s2)
                np.exp(s2, out=s2)
                s2 += 1.0
                np.reciprocal(s2, out=s2)
                np.dot(MT, z, out=xi_next)

    def cost(self) -> np.ndarray:
        """Per-sample cost J [B] of the last forward pass."""
        p = self.p
        np.multiply(self.S2, 2.0, out=self.TT)
        self.TT -= 1.0
        ctrl = (p.alpha * 2.0 / p.beta) * _logcosh(0.5 * p.beta * p.U * self.TT).sum(axis=(0, 1))
        XT = self.R[1:, self._rows[2], :]
        state = np.einsum("njb,nj,njb->b", XT, self.W, XT)
        return ctrl + state

    def loss_grad(self, theta: np.ndarray, xi0: np.ndarray, grad: np.ndarray,
                  weights: np.ndarray | None = None, relative: bool = False) -> None:
        """Forward + backward: writes ∂J̄/∂θ into ``grad`` and λ_0 = ∂J/∂ξ_0 into ``self.lam0``.

        J̄ = (1/B) Σ_b w_b J_b, the batch mean with optional per-sample weights ``weights`` [B] (default 1).
        ``relative``: the weights are further multiplied by mean(J)/J_b with J_b the sample's current cost (held
        fixed), so the step descends the batch mean of the relative cost J_b / J_b(θ) (see TrainConfig).
        """
        p = self.p
        N, nu = p.N, p.nu
        self.forward(theta, xi0)
        if relative:
            J = self.cost()
            J_mean = float(J.mean())
            rel = J_mean / np.maximum(J, 1e-12 * J_mean)
            weights = rel if weights is None else weights * rel
        K = unpack(theta, N, nu)[0]
        R, LT, G, TT, DA1, DA2 = self.R, self.LT, self.G, self.TT, self.DA1, self.DA2
        gT, dT, dH4, C4T = self._gT, self._dT, self._dH4, self._C4T
        r_xi = self._rows[2]
        o_da = self._o_da
        # Stage-local derivatives for all stages at once.
        np.multiply(self.S2, 2.0, out=TT)
        TT -= 1.0  # t = 2 s2 − 1
        np.multiply(TT, p.beta * p.U, out=gT)
        _expit(gT, out=gT)
        gT -= 0.5
        gT *= 2.0 * p.alpha * p.U  # ∂c/∂t = U α tanh(β u / 2) = U α (2σ(β u) − 1)
        if weights is not None:  # every source of the recursion scales with the sample's weight
            gT *= weights
        np.multiply(TT, TT, out=dT)
        np.subtract(1.0, dT, out=dT)  # tanh' of the output layer
        np.multiply(self.S1, self.S1, out=dH4)
        np.subtract(self.S1, dH4, out=dH4)  # s1 (1 − s1): tanh' of the hidden layer / 4
        np.multiply(self._C.transpose(0, 2, 1), 4.0, out=C4T)
        # G[i]'s parameter blocks: (K_i/s)^T for λ_i and UB^T (K_i/s)^T for g_{i−1}.
        np.multiply(K.transpose(0, 2, 1), self.inv_scale[:, None], out=G[:, NU:, o_da:o_da + nu])
        np.matmul(K.reshape(N * nu, NX), self.UBs, out=self._KsUB)
        G[:, :NU, o_da:o_da + nu] = self._KsUB.reshape(N, nu, NU).transpose(0, 2, 1)
        # The sources: ξ_i (state cost through G) and ∂c/∂t_{i−1} in LT, λ_N = ∂h_N/∂ξ_N.
        LT[:, NU + NX + nu:NU + NX + nu + NX, :] = R[:N, r_xi, :]
        LT[1:, NU + NX + nu + NX:, :] = gT[:N - 1]
        lamN = LT[N - 1, NU:NU + NX, :]
        np.multiply(R[N, r_xi, :], 2.0 * self.W[N - 1][:, None], out=lamN)
        if weights is not None:
            LT[:, NU + NX + nu:NU + NX + nu + NX, :] *= weights
            lamN *= weights
        gN = LT[N - 1, :NU, :]
        np.matmul(self.UBT, lamN, out=gN)
        gN += gT[N - 1]  # g_{N−1} = UB^T λ_N + ∂c/∂t_{N−1}
        for g, dt_i, da2, c4t, da1, dh4, Gi, src, out in self._bwd_views:  # i = N-1, ..., 0
            np.multiply(g, dt_i, out=da2)
            np.dot(c4t, da2, out=da1)
            da1 *= dh4
            np.dot(Gi, src, out=out)
        # ∂J̄/∂θ for all stages: ∂J/∂a1 [1; ξ]^T gives (k, K/s), ∂J/∂a2 [s1; 1]^T gives (C with h = 2 s1 − 1, b).
        gK, gk, gC, gb = unpack(grad, N, nu)
        inv_b = 1.0 / self.B
        G1, G2 = self._G1, self._G2
        np.matmul(DA1, R[:N, NU:NU + 1 + NX, :].transpose(0, 2, 1), out=G1)
        np.multiply(G1[:, :, 1:], self.inv_scale * inv_b, out=gK)
        np.multiply(G1[:, :, 0], inv_b, out=gk)
        np.matmul(DA2, R[:N, NU + 1 + NX:, :].transpose(0, 2, 1), out=G2)
        np.multiply(G2[:, :, nu], inv_b, out=gb)
        np.multiply(G2[:, :, :nu], 2.0 * inv_b, out=gC)
        gC -= gb[:, :, None]  # ∂J/∂a2 h^T = 2 ∂J/∂a2 s1^T − ∂J/∂a2 1 1^T


def _logcosh(x: np.ndarray) -> np.ndarray:
    ax = np.abs(x)
    return ax + np.log1p(np.exp(-2.0 * ax)) - math.log(2.0)


def chain_cost(theta: np.ndarray, p: Preset, xi0: np.ndarray, batch: int = 1000) -> np.ndarray:
    """Per-sample FH cost J of the network chain θ from initial states xi0 [M, 6]; returns [M]."""
    out = np.empty(len(xi0))
    chain = Chain(p, min(batch, len(xi0)))
    for s in range(0, len(xi0), chain.B):
        part = xi0[s:s + chain.B]
        if len(part) != chain.B:
            chain = Chain(p, len(part))
        chain.forward(theta, part)
        out[s:s + len(part)] = chain.cost()
    return out


# --------------------------------------------------------------------------------------------------------------
# Optimisers (state: one flat vector, so parameter averaging also averages the moments)


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (the preset is separate).

    Attributes:
        samples: total number of random initial states (over all workers).
        batch: mini-batch size per worker step.
        optimizer: ``adam`` or ``sgd`` (the paper's SGD with momentum, eq. 5).
        lr: initial step size α(0).
        lr_final: final step size; α(k) decays exponentially from lr to lr_final.
        momentum: η of eq. (5) (sgd only).
        adam_beta1, adam_beta2, adam_eps: Adam's moment decays and denominator guard.
        seed: seed of the initialisation and of the sample streams.
        near_fraction: fraction of each mini-batch drawn near the target: the uniform state scaled by a
            log-uniform factor s in [near_scale, 1] and weighted 1/s² (so small errors, where the RH law μ_0 spends
            the end of every reach, weigh like large ones). 0 = the paper's uniform sampling.
        near_scale: smallest scale factor of the near-target samples.
        rh_fraction: fraction of each mini-batch taken from receding-horizon closed loops of the current μ_0
            (uniform starts run for 1..rh_horizon steps): trains the chain from the states where the online law
            is evaluated (drawn once per sync block). 0 = off.
        rh_horizon: longest closed loop of those samples (steps).
        cost_weighting: ``absolute`` (the paper's expected cost) or ``relative``: each sample's gradient weighted
            by mean(J)/J with J its current chain cost, i.e. the expected relative cost, which the certificate's
            mean relative gap measures. Both have the same minimiser when the networks can represent the optimal
            policy; they differ in how the approximation error is spread over states (relative favours the states
            near the target, whose cost is small).
        sampling: how the uniform initial states of a mini-batch are drawn: ``uniform`` (independent draws, the
            paper's) or ``sobol``: each mini-batch is an independently scrambled Sobol' point set mapped onto the
            same box (randomised quasi-Monte Carlo). Every state is still uniform over the box, so the batch
            gradient stays an unbiased estimate of the gradient of the same expected cost; the points fill the box
            evenly, which lowers the variance of that estimate (5.4× at the shipped paper weights, 4–11× for the
            stage 0–9 networks, batch 2048). Needs a power-of-two batch (Sobol' balance).
        freeze_stages: the first ``freeze_stages`` stage networks are held fixed (their gradient is set to zero),
            the others are trained as usual. With 1, fine-tuning the chain (``--init``) leaves μ_0, and so the
            receding-horizon law and its closed loop, exactly as they were. 0 = train every stage.
        precision: ``float64`` or ``float32``: arithmetic of the unrolled chain (parameters, optimiser state and
            gradient accumulation are float64 either way; float32 is ~1.15× faster here).
        workers: training processes (parameter averaging between them).
        sync_every: worker steps between parameter averagings.
        checkpoint_every_s: wall-clock interval of periodic checkpoint saves (s).
    """

    samples: int = 10_000_000
    batch: int = 50
    optimizer: str = "adam"
    lr: float = 1e-3
    lr_final: float = 1e-5
    momentum: float = 0.9
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    adam_eps: float = 1e-8
    seed: int = 0
    near_fraction: float = 0.0
    near_scale: float = 0.01
    rh_fraction: float = 0.0
    rh_horizon: int = 150
    cost_weighting: str = "absolute"
    sampling: str = "uniform"
    freeze_stages: int = 0
    precision: str = "float64"
    workers: int = 2
    sync_every: int = 20
    checkpoint_every_s: float = 60.0

    def __post_init__(self) -> None:
        if self.precision not in ("float64", "float32"):
            raise ValueError(f"precision must be 'float64' or 'float32', not {self.precision!r}")
        if self.cost_weighting not in ("absolute", "relative"):
            raise ValueError(f"cost_weighting must be 'absolute' or 'relative', not {self.cost_weighting!r}")
        if self.sampling not in ("uniform", "sobol"):
            raise ValueError(f"sampling must be 'uniform' or 'sobol', not {self.sampling!r}")
        if self.sampling == "sobol" and int(self.batch) & (int(self.batch) - 1):
            raise ValueError(f"sampling 'sobol' needs a power-of-two batch (Sobol' balance), got {self.batch}")
        if int(self.freeze_stages) < 0:
            raise ValueError("freeze_stages must be >= 0")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer must be 'adam' or 'sgd', not {self.optimizer!r}")
        for name in ("samples", "batch", "workers", "sync_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not (self.lr > 0 and self.lr_final > 0):
            raise ValueError("lr and lr_final must be > 0")
        if not 0.0 <= self.near_fraction <= 1.0:
            raise ValueError("near_fraction must be in [0, 1]")
        if not (0.0 <= self.rh_fraction <= 1.0 and self.near_fraction + self.rh_fraction <= 1.0):
            raise ValueError("rh_fraction must be in [0, 1] and near_fraction + rh_fraction <= 1")
        if self.rh_horizon < 1:
            raise ValueError("rh_horizon must be >= 1")
        if not 0.0 < self.near_scale <= 1.0:
            raise ValueError("near_scale must be in (0, 1]")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError("momentum must be in [0, 1)")

    @property
    def steps(self) -> int:
        """Optimiser steps per worker."""
        return max(1, math.ceil(self.samples / (self.batch * self.workers)))

    def lr_at(self, step: int) -> float:
        """Step size α(k) at worker step k (exponential decay over the run)."""
        frac = min(1.0, step / max(1, self.steps - 1))
        return self.lr * (self.lr_final / self.lr) ** frac


class Optimizer:
    """SGD with momentum (eq. 5) or Adam over a flat state ``[θ, m, v]`` (v unused by sgd)."""

    def __init__(self, cfg: TrainConfig, P: int, state: np.ndarray) -> None:
        self.cfg = cfg
        self.P = P
        self.state = state
        self.theta = state[:P]
        self.m = state[P:2 * P]
        self.v = state[2 * P:3 * P]
        self._tmp = np.zeros(P)

    def step(self, grad: np.ndarray, k: int) -> None:
        """Apply one update with the gradient ``grad`` at worker step k (0-based)."""
        c, lr, tmp = self.cfg, self.cfg.lr_at(k), self._tmp
        if c.optimizer == "sgd":
            # eq. (5): w(k+1) = w(k) - α(k)∇J + η(w(k) - w(k-1)); m holds w(k) - w(k-1).
            self.m *= c.momentum
            np.multiply(grad, lr, out=tmp)
            self.m -= tmp
            self.theta += self.m
            return
        b1, b2 = c.adam_beta1, c.adam_beta2
        self.m *= b1
        np.multiply(grad, 1.0 - b1, out=tmp)
        self.m += tmp
        self.v *= b2
        np.multiply(grad, grad, out=tmp)
        tmp *= 1.0 - b2
        self.v += tmp
        t = k + 1
        step = lr * math.sqrt(1.0 - b2 ** t) / (1.0 - b1 ** t)
        np.sqrt(self.v, out=tmp)
        tmp += c.adam_eps * math.sqrt(1.0 - b2 ** t)
        np.divide(self.m, tmp, out=tmp)
        tmp *= step
        self.theta -= tmp


# --------------------------------------------------------------------------------------------------------------
# Training loop (single or multi process), checkpoints, progress


class Progress:
    """A one-line progress bar on a stream: samples, samples/s, running cost, ETA."""

    def __init__(self, total: int, stream: TextIO | None, interval_s: float = 0.5) -> None:
        self.total = total
        self.stream = stream
        self.tty = bool(stream is not None and stream.isatty())
        self.interval = interval_s if self.tty else 10.0
        self._last = 0.0

    def update(self, done: int, rate: float, cost: float, force: bool = False) -> None:
        """Redraw (at most every interval) with ``done`` samples, ``rate`` samples/s and the running cost."""
        if self.stream is None:
            return
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        frac = min(1.0, done / self.total)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        eta_s = f"{int(eta // 60)}:{int(eta % 60):02d}" if math.isfinite(eta) else "?"
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        line = (f"[{bar}] {100 * frac:5.1f}% {done:.3g}/{self.total:.3g} samples  {rate / 1e3:6.1f}k samples/s  "
                f"cost {cost:.5g}  ETA {eta_s}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        """End the progress line."""
        if self.stream is not None and self.tty:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class TrainResult:
    """Outcome of :func:`train`: the parameters and the run's record."""

    theta: np.ndarray
    samples: int
    steps: int
    seconds: float
    running_cost: float
    completed: bool  # False when interrupted (Ctrl-C / stop request) before all samples


def _identity(p: Preset, cfg: TrainConfig, init: np.ndarray | None = None) -> str:
    """What must match for a checkpoint to be resumed (the problem and the run, not the checkpoint interval)."""
    c = asdict(cfg)
    c.pop("checkpoint_every_s")
    for key, default in (("cost_weighting", "absolute"), ("sampling", "uniform"), ("freeze_stages", 0)):
        if c[key] == default:  # added later: checkpoints written before them stay resumable
            c.pop(key)
    ident: dict[str, Any] = {"preset": asdict(p), "train": c}
    if init is not None:
        ident["init_sha256"] = hashlib.sha256(np.ascontiguousarray(init, dtype=np.float64).tobytes()).hexdigest()
    return json.dumps(ident, sort_keys=True)


def pack(net: network.Network) -> np.ndarray:
    """The flat parameter vector θ of a network (inverse of :func:`unpack`)."""
    return np.concatenate([net.K.ravel(), net.k.ravel(), net.C.ravel(), net.b.ravel()]).astype(np.float64)


def save_checkpoint(path: Path, state: np.ndarray, step: int, seconds: float, cost: float, ident: str) -> None:
    """Write a resumable checkpoint atomically (optimiser state, worker step, elapsed time)."""
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, state=state, step=np.int64(step), seconds=np.float64(seconds), cost=np.float64(cost),
             identity=np.array(ident))
    tmp.replace(path)


def load_checkpoint(path: Path, ident: str, size: int) -> tuple[np.ndarray, int, float, float]:
    """Read a checkpoint written by the same preset and configuration; ValueError if it does not match."""
    with np.load(path, allow_pickle=False) as z:
        if str(z["identity"]) != ident:
            raise ValueError(f"checkpoint {path} was written by a different preset or training configuration; "
                             "delete it or use another --checkpoint path")
        state = np.array(z["state"], dtype=float)
        if state.shape != (size,):
            raise ValueError(f"checkpoint {path}: state has {state.size} values, expected {size}")
        return state, int(z["step"]), float(z["seconds"]), float(z["cost"])


_STOP = {"flag": False}


def _on_sigint(signum: int, frame: object) -> None:
    _STOP["flag"] = True


def _worker_rng(seed: int, rank: int, block: int) -> np.random.Generator:
    """The sample stream of one worker for one sync block (deterministic, so resuming needs no RNG state)."""
    return np.random.default_rng([int(seed), 1 + rank, block])


def _run_blocks(p: Preset, cfg: TrainConfig, rank: int, state: np.ndarray, start_step: int,
                sync: Callable[[int, float], bool], on_block: Callable[[int, float], None]) -> tuple[int, float]:
    """The training loop of one worker from ``start_step``; ``sync(step, cost)`` averages and returns stop."""
    # One BLAS thread per worker: the chain's products are small and the workers already occupy the cores
    # (an OpenBLAS thread spinning beside the other worker would take its core).
    with threadpool_limits(limits=1, user_api="blas"):
        return _worker_loop(p, cfg, rank, state, start_step, sync, on_block)


def _worker_loop(p: Preset, cfg: TrainConfig, rank: int, state: np.ndarray, start_step: int,
                 sync: Callable[[int, float], bool], on_block: Callable[[int, float], None]) -> tuple[int, float]:
    """The body of :func:`_run_blocks`: sample blocks, steps, a sync after each block."""
    P = n_params(p.N, p.nu)
    opt = Optimizer(cfg, P, state)
    chain = Chain(p, cfg.batch, np.dtype(cfg.precision))
    grad = np.zeros(P)
    steps, every = cfg.steps, cfg.sync_every
    relative = cfg.cost_weighting == "relative"
    frozen = [g[:cfg.freeze_stages] for g in unpack(grad, p.N, p.nu)]  # the held stages' gradient blocks
    run_cost = float("nan")
    k = start_step
    while k < steps:
        block = k // every
        rng = _worker_rng(cfg.seed, rank, block)
        n_here = min(every * (block + 1), steps) - k
        xi, w = draw_states(rng, n_here, cfg, p)
        m_rh = round(cfg.rh_fraction * cfg.batch)
        if m_rh:
            xi[:, cfg.batch - m_rh:] = rh_states(opt.theta, p, rng, n_here * m_rh, cfg.rh_horizon).reshape(
                n_here, m_rh, NX)
        for j in range(n_here):
            chain.loss_grad(opt.theta, xi[j], grad, None if w is None else w[j], relative)
            for g in frozen:
                g.fill(0.0)
            opt.step(grad, k + j)
        k += n_here
        c = float(chain.cost().mean())
        run_cost = c if not math.isfinite(run_cost) else 0.9 * run_cost + 0.1 * c
        stop = sync(k, run_cost)
        on_block(k, run_cost)
        if stop:
            break
    return k, run_cost


def draw_states(rng: np.random.Generator, n_batches: int, cfg: TrainConfig,
                p: Preset) -> tuple[np.ndarray, np.ndarray | None]:
    """Initial states [n_batches, B, 6] of the training distribution and their weights [n_batches, B] (or None).

    Uniform over the preset's box (independent draws, or one scrambled Sobol' set per batch with ``sampling`` =
    ``sobol``); with ``near_fraction`` > 0 the first part of each batch is scaled toward the target by log-uniform
    factors s in [near_scale, 1] and weighted 1/s² (see TrainConfig).
    """
    B = cfg.batch
    if cfg.sampling == "sobol":
        xi = np.stack([qmc.Sobol(d=NX, scramble=True, seed=rng).random(B) for _ in range(n_batches)])
        xi = (2.0 * xi - 1.0) * p.in_scale
    else:
        xi = sample_states(rng, n_batches * B, p).reshape(n_batches, B, NX)
    m = round(cfg.near_fraction * B)
    if m == 0:
        return xi, None
    s = np.exp(rng.uniform(math.log(cfg.near_scale), 0.0, size=(n_batches, m)))
    xi[:, :m] *= s[:, :, None]
    w = np.ones((n_batches, B))
    w[:, :m] = 1.0 / (s * s)
    return xi, w


def rh_states(theta: np.ndarray, p: Preset, rng: np.random.Generator, n: int, horizon: int) -> np.ndarray:
    """n states visited by the receding-horizon closed loop ξ_{t+1} = f(ξ_t, μ_0(ξ_t)) of the chain θ.

    Each starts uniform and runs an independent random number of steps in 1..horizon (ξ in m, m/s).
    """
    K, k, C, b = unpack(theta, p.N, p.nu)
    nu = p.nu
    A, Bm = step_matrices(p.dt)
    xi = sample_states(rng, n, p)
    stop = rng.integers(1, horizon + 1, size=n)
    # Speed (this runs once per sync block): the longest runs first, so the loops still running at step t are the
    # prefix Z[:m] and finished ones are not stepped further; μ_0 in the Chain's form, tanh(a) = 2σ(2a) − 1 with
    # σ(y) = 1/(1 + e^{−y}) and the biases and factors folded into augmented matrices (float64 tanh costs ~3× exp).
    order = np.argsort(-stop, kind="stable")
    n_running = np.searchsorted(-stop[order], -np.arange(1, int(stop.max()) + 2), side="right")  # stop >= t
    Z = np.zeros((n, NX + 1 + NU))  # [ξ | 1 | s2], s2 = σ(2 a2) of the output layer
    Z[:, :NX] = xi[order]
    Z[:, NX] = 1.0
    S1 = np.ones((n, nu + 1))  # [s1 | 1], s1 = σ(2 a1) of the hidden layer
    W1 = np.vstack([-2.0 * (K[0] / p.in_scale).T, -2.0 * k[0]])  # [7, ν]: −2 a1 = [ξ | 1] W1
    W2 = np.vstack([-4.0 * C[0].T, -2.0 * (b[0] - C[0].sum(axis=1))])  # [ν+1, 3]: −2 a2 = [s1 | 1] W2
    UBT = p.U * Bm.T
    M = np.vstack([A.T, -UBT.sum(axis=0, keepdims=True), 2.0 * UBT])  # ξ' = [ξ | 1 | s2] M
    nxt = np.empty((n, NX))
    out = np.empty_like(xi)
    with np.errstate(over="ignore"):  # exp(−y) = inf gives σ(y) = 0 exactly
        for t in range(1, int(stop.max()) + 1):
            m, m_next = n_running[t - 1], n_running[t]
            s1 = S1[:m, :nu]
            np.matmul(Z[:m, :NX + 1], W1, out=s1)
            np.exp(s1, out=s1)
            s1 += 1.0
            np.reciprocal(s1, out=s1)
            s2 = Z[:m, NX + 1:]
            np.matmul(S1[:m], W2, out=s2)
            np.exp(s2, out=s2)
            s2 += 1.0
            np.reciprocal(s2, out=s2)
            np.matmul(Z[:m], M, out=nxt[:m])
            Z[:m, :NX] = nxt[:m]
            out[order[m_next:m]] = nxt[m_next:m]  # the loops that stop after step t
    return out


def _child(p: Preset, cfg: TrainConfig, rank: int, shm_name: str, size: int, start_step: int,
           barrier: Any, state0: np.ndarray) -> None:
    """Entry point of worker process ``rank`` >= 1 (parameter averaging through the shared block), starting from
    ``state0`` (the parameters and optimiser moments at the start: the shared rows may already hold the first
    worker's state after its first block when a slow fork gets here)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and tells us to stop
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        W = cfg.workers
        rows = np.ndarray((W + 1, size), dtype=float, buffer=shm.buf)  # rows 0..W-1 states, row W control
        state = state0.copy()

        def sync(step: int, cost: float) -> bool:
            rows[rank] = state
            rows[W, 1 + rank] = cost
            barrier.wait(timeout=120)
            np.mean(rows[:W], axis=0, out=state)
            stop = bool(rows[W, 0] != 0.0)
            barrier.wait(timeout=120)
            return stop

        _run_blocks(p, cfg, rank, state, start_step, sync, lambda k, c: None)
    finally:
        shm.close()


def train(p: Preset, cfg: TrainConfig, checkpoint: str | Path | None = None, progress: TextIO | None = None,
          stop: Callable[[], bool] | None = None, init: np.ndarray | None = None) -> TrainResult:
    """Train the chain for preset ``p``; resumes from ``checkpoint`` if it exists and saves it periodically.

    Ctrl-C (SIGINT, in the main thread) or ``stop()`` returning True ends the run at the next sync with a
    checkpoint saved; ``TrainResult.completed`` then is False. ``progress`` gets a progress bar (e.g. stderr).
    ``init`` (flat θ, see :func:`pack`) starts from trained parameters instead of the initialisation rule
    (continued training with a fresh optimiser state and step-size schedule).
    """
    P = n_params(p.N, p.nu)
    size = 3 * P
    if init is not None and np.shape(init) != (P,):
        raise ValueError(f"init has {np.size(init)} parameters, the preset's chain has {P} (N={p.N}, nu={p.nu})")
    if cfg.freeze_stages >= p.N:
        raise ValueError(f"freeze_stages={cfg.freeze_stages} holds every one of the N={p.N} stages: nothing to train")
    ident = _identity(p, cfg, init)
    ckpt = Path(checkpoint) if checkpoint else None
    start_step, seconds_before, cost0 = 0, 0.0, float("nan")
    if ckpt is not None and ckpt.exists():
        state, start_step, seconds_before, cost0 = load_checkpoint(ckpt, ident, size)
    else:
        state = np.zeros(size)
        state[:P] = init_params(p.N, p.nu, np.random.default_rng([int(cfg.seed), 0])) if init is None else init
    samples_per_step = cfg.batch * cfg.workers
    bar = Progress(cfg.steps * samples_per_step, progress)
    t0 = time.monotonic()
    last_save = [t0]
    _STOP["flag"] = False
    old_handler = None
    if threading.current_thread() is threading.main_thread():  # signal handlers only there
        old_handler = signal.signal(signal.SIGINT, _on_sigint)

    def want_stop() -> bool:
        return _STOP["flag"] or (stop is not None and stop())

    def on_block(k: int, cost: float) -> None:
        elapsed = time.monotonic() - t0
        rate = (k - start_step) * samples_per_step / elapsed if elapsed > 0 else 0.0
        bar.update(k * samples_per_step, rate, cost)
        if ckpt is not None and time.monotonic() - last_save[0] >= cfg.checkpoint_every_s:
            save_checkpoint(ckpt, state, k, seconds_before + elapsed, cost, ident)
            last_save[0] = time.monotonic()

    procs: list[Any] = []
    shm = None
    try:
        if cfg.workers == 1:
            k, cost = _run_blocks(p, cfg, 0, state, start_step, lambda k, c: want_stop(), on_block)
        else:
            ctx = mp.get_context("fork")
            shm = shared_memory.SharedMemory(create=True, size=(cfg.workers + 1) * size * 8)
            rows = np.ndarray((cfg.workers + 1, size), dtype=float, buffer=shm.buf)
            rows[0] = state
            rows[cfg.workers] = 0.0
            barrier = ctx.Barrier(cfg.workers)
            for r in range(1, cfg.workers):
                pr = ctx.Process(target=_child, args=(p, cfg, r, shm.name, size, start_step, barrier, state.copy()),
                                 daemon=True)
                pr.start()
                procs.append(pr)
            W = cfg.workers
            mean_cost = {"value": float("nan")}  # the workers' running costs, averaged at each sync

            def sync(step: int, cost: float) -> bool:
                rows[0] = state
                s = want_stop()
                rows[W, 0] = 1.0 if s else 0.0
                rows[W, 1] = cost
                barrier.wait(timeout=120)
                np.mean(rows[:W], axis=0, out=state)
                costs = rows[W, 1:W + 1].copy()
                barrier.wait(timeout=120)
                mean_cost["value"] = float(np.mean(costs))
                return s

            k, cost = _run_blocks(p, cfg, 0, state, start_step, sync, on_block)
            cost = mean_cost["value"]
            for pr in procs:
                pr.join(timeout=60)
                if pr.exitcode != 0:
                    raise RuntimeError(f"training worker exited with code {pr.exitcode}")
    finally:
        for pr in procs:
            if pr.is_alive():
                pr.terminate()
                pr.join(5)
        if shm is not None:
            shm.close()
            shm.unlink()
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
        bar.close()
    elapsed = seconds_before + time.monotonic() - t0
    if ckpt is not None:
        save_checkpoint(ckpt, state, k, elapsed, cost, ident)
    if not math.isfinite(cost):
        cost = cost0
    return TrainResult(theta=state[:P].copy(), samples=k * samples_per_step, steps=k, seconds=elapsed,
                       running_cost=cost, completed=k >= cfg.steps)


def snapshot(p: Preset, cfg: TrainConfig, checkpoint: str | Path, init: np.ndarray | None = None) -> TrainResult:
    """The state of a run (in progress or interrupted) from its checkpoint, as a TrainResult for :func:`export`."""
    ckpt = Path(checkpoint)
    if not ckpt.exists():
        raise ValueError(f"checkpoint {ckpt} does not exist")
    P = n_params(p.N, p.nu)
    state, step, seconds, cost = load_checkpoint(ckpt, _identity(p, cfg, init), 3 * P)
    return TrainResult(theta=state[:P].copy(), samples=step * cfg.batch * cfg.workers, steps=step,
                       seconds=seconds, running_cost=cost, completed=step >= cfg.steps)


# --------------------------------------------------------------------------------------------------------------
# Export


def to_network(theta: np.ndarray, p: Preset, meta: dict[str, Any] | None = None) -> network.Network:
    """The trained chain θ as a :class:`network.Network` (copies)."""
    K, k, C, b = unpack(np.array(theta, dtype=float, copy=True), p.N, p.nu)
    return network.Network(K=K, k=k, C=C, b=b, in_scale=p.in_scale.copy(), dt=p.dt, U=p.U, alpha=p.alpha,
                           beta=p.beta, V=np.asarray(p.V, dtype=float), VN=np.asarray(p.VN, dtype=float),
                           meta=dict(meta or {}))


def heldout_cost(theta: np.ndarray, p: Preset, n: int = 10_000, seed: int = 999) -> float:
    """Mean FH chain cost over n held-out initial states (a fixed stream independent of the training seeds)."""
    xi0 = sample_states(np.random.default_rng([seed, 7777]), n, p)
    return float(chain_cost(theta, p, xi0).mean())


def export(result: TrainResult, p: Preset, cfg: TrainConfig, out: str | Path, *,
           certify: bool = True, certify_kwargs: dict[str, Any] | None = None,
           log: TextIO | None = None, extra_meta: dict[str, Any] | None = None) -> network.Network:
    """Write the weights file for a training result, with its record and (by default) its certificate.

    The certificate is :func:`jamesd.training.exact.certify` of the trained chain (FH and RH gaps against the exact
    solver); ``certify_kwargs`` passes sizes (n_fh, n_rh, rh_steps, seed) to it.
    """
    meta: dict[str, Any] = {
        "preset": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(p).items()},
        "samples": int(result.samples),
        "seed": int(cfg.seed),
        "training_seconds": round(float(result.seconds), 3),
        "train": asdict(cfg),
        "final_cost": {"running": float(result.running_cost), "heldout_mean": heldout_cost(result.theta, p)},
        "completed": bool(result.completed),
        "package_version": jamesd.__version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "numpy": np.__version__},
        **(extra_meta or {}),
    }
    net = to_network(result.theta, p, meta)
    if certify:
        from jamesd.training import exact  # the exact FH solver / exact MPC (problem part B)

        if log is not None:
            log.write("certifying against the exact solver...\n")
            log.flush()
        t0 = time.monotonic()
        cert = exact.certify(net.mu, p, **(certify_kwargs or {}))
        cert = dict(cert)
        cert.setdefault("seconds", round(time.monotonic() - t0, 3))
        net.meta["certificate"] = cert
    else:
        net.meta["certificate"] = None
    network.save(net, out)
    return net
