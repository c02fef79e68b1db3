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
    sizes = (N * nu * NX, N * nu, N * NU * nu, N * NU)
    o = np.cumsum((0, *sizes))
    return (theta[o[0]:o[1]].reshape(N, nu, NX), theta[o[1]:o[2]].reshape(N, nu),
            theta[o[2]:o[3]].reshape(N, NU, nu), theta[o[3]:o[4]].reshape(N, NU))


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

    Speed (one step is ~13 numpy calls per stage, dominated by call overhead and exp): tanh is evaluated as
    ``tanh(a) = 2σ(2a) − 1`` with the logistic σ (numpy's float64 tanh is not vectorised on this class of CPU and
    costs ~3× more than exp), and the biases, the factors 2 and the affine map from σ to tanh are folded into
    augmented weight matrices, so a stage's forward pass is product, σ, product, σ, dynamics. ``dtype=float32``
    runs the chain in single precision (parameters, optimiser and gradients stay float64): ~1.3× faster here.
    """

    def __init__(self, p: Preset, batch: int, dtype: type = np.float64) -> None:
        self.p = p
        self.dtype = dt = np.dtype(dtype)
        self.B = B = int(batch)
        N, nu = p.N, p.nu
        A, Bm = step_matrices(p.dt)
        UBT = p.U * Bm.T  # [3, 6]
        # Z[i] = [ξ_i | 1 | s2_i] with s2 = σ(2 a2) = (1 + t)/2 and u = U t = U (2 s2 − 1), so that
        # ξ_{i+1} = ξ_i A^T + u B^T = Z[i] M with M = [A^T; −Σ_j U B^T_j; 2 U B^T] (row vectors).
        self.M = np.vstack([A.T, -UBT.sum(axis=0, keepdims=True), 2.0 * UBT]).astype(dt)  # [10, 6]
        self.UB = np.ascontiguousarray(p.U * Bm, dtype=dt)  # [6, 3]: ∂ξ_{i+1}/∂t_i
        self.inv_scale = 1.0 / p.in_scale
        W = state_weights(p)
        self.W = W.astype(dt)  # [N, 6]: W[i] weighs ξ_{i+1}
        self.Z = np.zeros(dtype=dt, shape=(N + 1, B, NX + 1 + NU))
        self.Z[:, :, NX] = 1.0
        self.X = self.Z[:, :, :NX]  # ξ_0..ξ_N (view)
        self.S2 = self.Z[:N, :, NX + 1:]  # σ(2 a2) of stages 0..N-1 (view)
        self.S1 = np.zeros(dtype=dt, shape=(N, B, nu + 1))  # [σ(2 a1) | 1] of the hidden layers
        self.S1[:, :, nu] = 1.0
        self.H = np.zeros(dtype=dt, shape=(N, B, nu))  # h = tanh(a1), a1 = K ξ/s + k (after backward)
        self.T = np.zeros(dtype=dt, shape=(N, B, NU))  # output tanh t; u = U t (after cost() or backward)
        self._W1 = np.zeros(dtype=dt, shape=(N, NX + 1, nu))  # ±2 [(K/s)^T; k]
        self._W2 = np.zeros(dtype=dt, shape=(N, nu + 1, NU))  # 2 [2 C^T; b − C 1]
        self._C = np.zeros(dtype=dt, shape=(N, NU, nu))  # C in the chain's dtype
        # L[i] = [λ_{i+1} | ∂J/∂a1_i | ξ_i] and Mb[i] = [A; K_i/s; 2 W_{i-1}] give λ_i = L[i] Mb[i] in one product.
        self.L = np.zeros(dtype=dt, shape=(N, B, NX + nu + NX))
        self.DA1 = self.L[:, :, NX:NX + nu]  # ∂J/∂a1 (view)
        self.Mb = np.zeros(dtype=dt, shape=(N, NX + nu + NX, NX))
        self.Mb[:, :NX, :] = A
        for i in range(1, N):
            self.Mb[i, NX + nu:, :] = np.diag(2.0 * W[i - 1])
        self.DA2 = np.zeros(dtype=dt, shape=(N, B, NU))  # ∂J/∂a2
        self.lam0 = np.zeros(dtype=dt, shape=(B, NX))  # λ_0 = ∂J/∂ξ_0 (per sample) after loss_grad
        self._tmp3 = np.zeros(dtype=dt, shape=(B, NU))
        self._tmp_nu = np.zeros(dtype=dt, shape=(B, nu))
        self._gT = np.zeros(dtype=dt, shape=(N, B, NU))
        self._dT = np.zeros(dtype=dt, shape=(N, B, NU))
        self._dH = np.zeros(dtype=dt, shape=(N, B, nu))

    def forward(self, theta: np.ndarray, xi0: np.ndarray) -> None:
        """Unroll the chain from xi0 [B, 6]; fills X (ξ_0..ξ_N) and the activations."""
        p = self.p
        nu = p.nu
        K, k, C, b = unpack(theta, p.N, nu)
        W1, W2 = self._W1, self._W2
        single = self.dtype == np.float32
        g = -2.0 if single else 2.0  # W1 gives −2 a1 for the exp form, +2 a1 for expit
        np.multiply(K.transpose(0, 2, 1), g * self.inv_scale[:, None], out=W1[:, :NX, :])
        np.multiply(k, g, out=W1[:, NX, :])
        np.multiply(C.transpose(0, 2, 1), 4.0, out=W2[:, :nu, :])
        np.copyto(self._C, C, casting="same_kind")
        np.sum(self._C, axis=2, out=W2[:, nu, :])
        np.subtract(b, W2[:, nu, :], out=W2[:, nu, :])
        W2[:, nu, :] *= 2.0
        Z, S1, M = self.Z, self.S1, self.M
        Z[0, :, :NX] = xi0
        with np.errstate(over="ignore"):  # exp(−2 a1) = inf gives σ = 0 exactly
            for i in range(p.N):
                s1 = S1[i, :, :nu]
                np.matmul(Z[i, :, :NX + 1], W1[i], out=s1)
                if single:  # σ(2 a1) = 1 / (1 + exp(−2 a1)): float32 exp is vectorised, expit is not
                    np.exp(s1, out=s1)
                    s1 += 1.0
                    np.reciprocal(s1, out=s1)
                else:
                    _expit(s1, out=s1)
                s2 = Z[i, :, NX + 1:]
                np.matmul(S1[i], W2[i], out=s2)
                _expit(s2, out=s2)
                np.matmul(Z[i], M, out=Z[i + 1, :, :NX])

    def cost(self) -> np.ndarray:
        """Per-sample cost J [B] of the last forward pass."""
        p = self.p
        np.multiply(self.S2, 2.0, out=self.T)
        self.T -= 1.0
        ctrl = (p.alpha * 2.0 / p.beta) * _logcosh(0.5 * p.beta * p.U * self.T).sum(axis=(0, 2))
        state = np.einsum("nbj,nj,nbj->b", self.X[1:], self.W, self.X[1:])
        return ctrl + state

    def loss_grad(self, theta: np.ndarray, xi0: np.ndarray, grad: np.ndarray,
                  weights: np.ndarray | None = None) -> None:
        """Forward + backward: writes ∂J̄/∂θ into ``grad`` and λ_0 = ∂J/∂ξ_0 into ``self.lam0``.

        J̄ = (1/B) Σ_b w_b J_b, the batch mean with optional per-sample weights ``weights`` [B] (default 1).
        """
        p = self.p
        N, nu = p.N, p.nu
        self.forward(theta, xi0)
        K = unpack(theta, N, nu)[0]
        C = self._C
        X, H, T, L, Mb = self.X, self.H, self.T, self.L, self.Mb
        gT, dT, dH = self._gT, self._dT, self._dH
        # Stage-local derivatives for all stages at once.
        np.multiply(self.S2, 2.0, out=T)
        T -= 1.0  # t = 2 s2 − 1
        np.multiply(T, p.beta * p.U, out=gT)
        _expit(gT, out=gT)
        gT -= 0.5
        gT *= 2.0 * p.alpha * p.U  # ∂c/∂t = U α tanh(β u / 2) = U α (2σ(β u) − 1)
        if weights is not None:  # every source of the recursion scales with the sample's weight
            gT *= weights[None, :, None]
        np.multiply(T, T, out=dT)
        np.subtract(1.0, dT, out=dT)  # tanh' of the output layer
        np.multiply(self.S1[:, :, :nu], 2.0, out=H)
        H -= 1.0  # h = 2 s1 − 1
        np.multiply(H, H, out=dH)
        np.subtract(1.0, dH, out=dH)  # tanh' of the hidden layer
        np.multiply(K, self.inv_scale, out=Mb[:, NX:NX + nu, :])
        L[:, :, NX + nu:] = X[:N]
        np.multiply(X[N], 2.0 * self.W[N - 1], out=L[N - 1, :, :NX])  # λ_N = ∂h_N/∂ξ_N
        if weights is not None:
            L[:, :, NX + nu:] *= weights[None, :, None]
            L[N - 1, :, :NX] *= weights[:, None]
        tmp3, tmp_nu, DA2, DA1 = self._tmp3, self._tmp_nu, self.DA2, self.DA1
        for i in range(N - 1, -1, -1):
            np.matmul(L[i, :, :NX], self.UB, out=tmp3)  # λ_{i+1} ∂f/∂t_i
            tmp3 += gT[i]
            np.multiply(tmp3, dT[i], out=DA2[i])
            np.dot(DA2[i], C[i], out=tmp_nu)
            np.multiply(tmp_nu, dH[i], out=DA1[i])
            np.matmul(L[i], Mb[i], out=L[i - 1, :, :NX] if i > 0 else self.lam0)
        gK, gk, gC, gb = unpack(grad, N, nu)
        inv_b = 1.0 / self.B
        np.matmul(DA1.transpose(0, 2, 1), X[:N], out=gK)
        gK *= self.inv_scale * inv_b
        np.sum(DA1, axis=1, out=gk)
        gk *= inv_b
        np.matmul(DA2.transpose(0, 2, 1), H, out=gC)
        gC *= inv_b
        np.sum(DA2, axis=1, out=gb)
        gb *= inv_b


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
        precision: ``float64`` or ``float32``: arithmetic of the unrolled chain (parameters, optimiser state and
            gradient accumulation are float64 either way; float32 is ~1.3× faster here).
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
    precision: str = "float64"
    workers: int = 2
    sync_every: int = 20
    checkpoint_every_s: float = 60.0

    def __post_init__(self) -> None:
        if self.precision not in ("float64", "float32"):
            raise ValueError(f"precision must be 'float64' or 'float32', not {self.precision!r}")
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
    P = n_params(p.N, p.nu)
    opt = Optimizer(cfg, P, state)
    chain = Chain(p, cfg.batch, np.dtype(cfg.precision))
    grad = np.zeros(P)
    steps, every = cfg.steps, cfg.sync_every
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
            chain.loss_grad(opt.theta, xi[j], grad, None if w is None else w[j])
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

    Uniform over the preset's box; with ``near_fraction`` > 0 the first part of each batch is scaled toward the
    target by log-uniform factors s in [near_scale, 1] and weighted 1/s² (see TrainConfig).
    """
    B = cfg.batch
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
    Ks = K[0] / p.in_scale
    A, Bm = step_matrices(p.dt)
    xi = sample_states(rng, n, p)
    stop = rng.integers(1, horizon + 1, size=n)
    out = np.empty_like(xi)
    for t in range(1, int(stop.max()) + 1):
        u = p.U * np.tanh(np.tanh(xi @ Ks.T + k[0]) @ C[0].T + b[0])
        xi = xi @ A.T + u @ Bm.T
        hit = stop == t
        out[hit] = xi[hit]
    return out


def _child(p: Preset, cfg: TrainConfig, rank: int, shm_name: str, size: int, start_step: int,
           barrier: Any) -> None:
    """Entry point of worker process ``rank`` >= 1 (parameter averaging through the shared block)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and tells us to stop
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        W = cfg.workers
        rows = np.ndarray((W + 1, size), dtype=float, buffer=shm.buf)  # rows 0..W-1 states, row W control
        state = rows[0].copy()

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
                pr = ctx.Process(target=_child, args=(p, cfg, r, shm.name, size, start_step, barrier), daemon=True)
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

    The certificate is :func:`jamesd.planner.exact.certify` of the trained chain (FH and RH gaps against the exact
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
        from jamesd.planner import exact  # the exact FH solver / exact MPC (problem part B)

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
