"""The trained stage networks of eq. (4): the weights file (load, validate, save) and the forward passes.

A weights file is an ``.npz`` readable with ``np.load(path, allow_pickle=False)`` holding (the contract other
tools read):

* ``K`` float64 [N, ν, 6], ``k`` [N, ν], ``C`` [N, 3, ν], ``b`` [N, 3]: the N stage networks
  ``μ_i(ξ) = U·tanh(C_i·tanh(K_i·(ξ / in_scale) + k_i) + b_i)``;
* ``in_scale`` [6]: input normalisation (m, m/s), order of ξ ``[dx, dvx, dy, dvy, dz, dvz]``;
* scalars ``dt`` (s), ``U`` (m/s²), ``alpha``, ``beta``, ``N``; ``V`` [6] running and ``VN`` [6] terminal
  state weights;
* ``meta``: a JSON string (preset, samples, seed, training time, final cost, package version, certificate).

:func:`load` validates everything once, at start-up, with a :class:`WeightsError` naming the problem; the online
planner then uses :class:`Mu0`, the forward pass of the first stage network (the RH law) with preallocated buffers.
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jamesd.planner.problem import NU, NX, Preset

#: The shipped weights directory: ``jamesd/weights`` is the repository's ``weights/`` (a link in the source tree,
#: a copy inside a built wheel), so the default is found by editable and regular installs alike.
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
#: The daemon's default planner (the ``reach`` preset).
DEFAULT_WEIGHTS = WEIGHTS_DIR / "reach_rh.npz"

_ARRAYS = ("K", "k", "C", "b", "in_scale", "V", "VN")
_SCALARS = ("dt", "U", "alpha", "beta", "N")
_REQUIRED = (*_ARRAYS, *_SCALARS, "meta")


class WeightsError(ValueError):
    """A weights file is missing, malformed, or incompatible with the loop; the message says which and why."""


@dataclass
class Network:
    """The N stage networks of one trained problem (all arrays float64, SI units).

    Attributes:
        K: hidden weights [N, ν, 6] (act on ξ / in_scale).
        k: hidden biases [N, ν].
        C: output weights [N, 3, ν].
        b: output biases [N, 3].
        in_scale: input normalisation [6] (m, m/s).
        dt: planner step (s).
        U: control bound (m/s²).
        alpha, beta: control-cost parameters of eq. (11).
        V: running state weights [6]; VN: terminal state weights [6].
        meta: training record (preset, samples, seed, time, cost, version, certificate).
    """

    K: np.ndarray
    k: np.ndarray
    C: np.ndarray
    b: np.ndarray
    in_scale: np.ndarray
    dt: float
    U: float
    alpha: float
    beta: float
    V: np.ndarray
    VN: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def N(self) -> int:  # noqa: N802 (the paper's name)
        """Horizon (number of stage networks)."""
        return int(self.K.shape[0])

    @property
    def nu(self) -> int:
        """Hidden units per stage network (ν)."""
        return int(self.K.shape[1])

    def preset(self, name: str | None = None) -> Preset:
        """The finite-horizon problem these networks were trained for (sampling ranges from ``in_scale``)."""
        return Preset(
            name=name or str(self.meta.get("preset", {}).get("name", "weights")),
            alpha=float(self.alpha), beta=float(self.beta), V=tuple(float(v) for v in self.V),
            VN=tuple(float(v) for v in self.VN), N=self.N, nu=self.nu, dt=float(self.dt), U=float(self.U),
            pos_range=float(self.in_scale[0]), vel_range=float(self.in_scale[1]),
        )

    def mu(self, i: int, xi: np.ndarray) -> np.ndarray:
        """Stage network i on a batch: xi [B, 6] (m, m/s) -> u [B, 3] (m/s²). Allocates; not for the tick."""
        z = np.asarray(xi, dtype=float) / self.in_scale
        h = np.tanh(z @ self.K[i].T + self.k[i])
        return self.U * np.tanh(h @ self.C[i].T + self.b[i])

    def mu0(self) -> Mu0:
        """The RH law μ_0 as a callable ``mu0(ξ) -> u`` [3] (m/s²) with preallocated buffers."""
        return Mu0(self)


class Mu0:
    """μ_0(ξ) for one sample with preallocated buffers: the receding-horizon law, evaluated every planner step.

    Built once from the network (the input normalisation folded into the hidden weights), then per call only
    computes ``u = U·tanh(C_0·tanh(K_0·(ξ / in_scale) + k_0) + b_0)`` into its own buffers, allocation-free.
    """

    def __init__(self, net: Network) -> None:
        self._K = np.ascontiguousarray(net.K[0] / net.in_scale)  # K_0 acting on ξ directly [ν, 6] (1/m, s/m)
        self._k = np.array(net.k[0])  # hidden biases [ν]
        self._C = np.ascontiguousarray(net.C[0])  # output weights [3, ν]
        self._b = np.array(net.b[0])  # output biases [3]
        self._U = float(net.U)  # control bound (m/s²)
        self._hidden = np.zeros(net.nu)
        self.u = np.zeros(NU)  # the output buffer (m/s²)

    def __call__(self, xi: np.ndarray) -> np.ndarray:
        """μ_0(ξ) for ξ [6] (m, m/s, order [dx, dvx, dy, dvy, dz, dvz]); returns the ``u`` buffer [3] (m/s²),
        overwritten by the next call."""
        h = np.dot(self._K, xi, out=self._hidden)
        h += self._k
        np.tanh(h, out=h)
        u = np.dot(self._C, h, out=self.u)
        u += self._b
        np.tanh(u, out=u)
        u *= self._U
        return u


def _check_period(dt: float, period_s: float) -> None:
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise WeightsError(f"loop period must be a positive number of seconds, not {period_s!r}")
    ratio = dt / period_s
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-6 * max(1.0, ratio):
        raise WeightsError(
            f"loop period {period_s * 1e3:g} ms does not divide the planner step dt = {dt * 1e3:g} ms "
            f"(dt/period = {ratio:.6g}); use a period such as {dt * 1e3:g}, {dt * 500:g} or {dt * 250:g} ms, "
            "or weights trained with a compatible dt")


def ticks_per_step(dt: float, period_s: float) -> int:
    """Loop ticks per planner step (dt / period, an integer); WeightsError if the period does not divide dt."""
    _check_period(dt, period_s)
    return round(dt / period_s)


def validate(net: Network, period_s: float | None = None, source: str = "weights") -> Network:
    """Check shapes, finiteness and parameter ranges (and that ``period_s`` divides dt); returns ``net``."""
    K = net.K
    if K.ndim != 3 or K.shape[2] != NX or K.shape[0] < 1 or K.shape[1] < 1:
        raise WeightsError(f"{source}: K must have shape [N, nu, {NX}], got {list(K.shape)}")
    N, nu = K.shape[0], K.shape[1]
    expect = {"k": (N, nu), "C": (N, NU, nu), "b": (N, NU), "in_scale": (NX,), "V": (NX,), "VN": (NX,)}
    for name, shape in expect.items():
        arr = getattr(net, name)
        if arr.shape != shape:
            raise WeightsError(f"{source}: {name} must have shape {list(shape)} (N={N}, nu={nu}), "
                               f"got {list(arr.shape)}")
    for name in _ARRAYS:
        arr = getattr(net, name)
        if not np.all(np.isfinite(arr)):
            bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise WeightsError(f"{source}: {name} has {bad} non-finite value(s)")
    for name in ("dt", "U", "alpha", "beta"):
        v = getattr(net, name)
        if not (math.isfinite(v) and v > 0.0):
            raise WeightsError(f"{source}: {name} must be a positive finite number, got {v!r}")
    if np.any(net.in_scale <= 0.0):
        raise WeightsError(f"{source}: in_scale must be positive, got {net.in_scale.tolist()}")
    if np.any(net.V < 0.0) or np.any(net.VN < 0.0):
        raise WeightsError(f"{source}: state weights V and VN must be >= 0")
    if period_s is not None:
        try:
            _check_period(net.dt, period_s)
        except WeightsError as e:
            raise WeightsError(f"{source}: {e}") from None
    return net


#: What a weights file is, for the messages about a file that is not one.
WEIGHTS_FILE_IS = ("a weights file is the .npz archive jamesd-train writes (numpy arrays K, k, C, b, in_scale, V, "
                   "VN, scalars dt, U, alpha, beta, N and a JSON meta with the certificate; weights/README.md)")


def _check_is_npz(path: Path) -> None:
    """WeightsError saying what a weights file is when ``path`` is not a zip archive (.npz) at all."""
    try:
        with path.open("rb") as f:
            head = f.read(512)
    except OSError as e:
        raise WeightsError(f"{path}: cannot read the weights file ({e})") from None
    if head.startswith(b"PK\x03\x04"):
        return
    if head.startswith(b"\x93NUMPY"):
        what = "a single numpy array (.npy)"
    elif head.lstrip().startswith(b"{"):
        what = "JSON text" + (f" (the record beside a weights file: use {path.with_suffix('.npz').name})"
                              if path.suffix == ".json" else "")
    elif not head:
        what = "empty"
    elif all(32 <= c < 127 or c in b"\t\r\n" for c in head):
        what = "a text file"
    else:
        what = "not a zip archive"
    raise WeightsError(f"{path}: not a weights file: {what}; {WEIGHTS_FILE_IS}")


def load(path: str | Path, period_s: float | None = None) -> Network:
    """Load and validate a weights file; ``period_s`` (s), if given, must divide its dt. Raises WeightsError."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise WeightsError(f"{src}: no such weights file")
    _check_is_npz(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {key: z[key] for key in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:  # truncated, object arrays
        raise WeightsError(f"{src}: not a readable .npz weights file ({e}); {WEIGHTS_FILE_IS}") from None
    missing = [key for key in _REQUIRED if key not in data]
    if missing:
        raise WeightsError(f"{src}: missing field(s) {', '.join(missing)}")
    arrays: dict[str, np.ndarray] = {}
    for key in _ARRAYS:
        arr = data[key]
        if arr.dtype.kind not in "fiu":
            raise WeightsError(f"{src}: {key} must be a float array, got dtype {arr.dtype}")
        arrays[key] = np.ascontiguousarray(arr, dtype=np.float64)
    scalars: dict[str, float] = {}
    for key in _SCALARS:
        arr = data[key]
        if arr.shape != () or arr.dtype.kind not in "fiu":
            raise WeightsError(f"{src}: {key} must be a numeric scalar, got shape {list(arr.shape)} "
                               f"dtype {arr.dtype}")
        scalars[key] = float(arr)
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as e:
        raise WeightsError(f"{src}: meta is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise WeightsError(f"{src}: meta must be a JSON object")
    net = Network(K=arrays["K"], k=arrays["k"], C=arrays["C"], b=arrays["b"], in_scale=arrays["in_scale"],
                  dt=scalars["dt"], U=scalars["U"], alpha=scalars["alpha"], beta=scalars["beta"],
                  V=arrays["V"], VN=arrays["VN"], meta=meta)
    if scalars["N"] != net.K.shape[0]:
        raise WeightsError(f"{src}: N = {scalars['N']:g} but K holds {net.K.shape[0]} stage networks")
    return validate(net, period_s, src)


def save(net: Network, path: str | Path) -> Path:
    """Validate and write ``net`` to ``path`` (.npz, no pickles); written atomically; returns the path."""
    path = Path(path)
    validate(net, None, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, K=net.K.astype(np.float64), k=net.k.astype(np.float64), C=net.C.astype(np.float64),
             b=net.b.astype(np.float64), in_scale=np.asarray(net.in_scale, dtype=np.float64),
             dt=np.float64(net.dt), U=np.float64(net.U), alpha=np.float64(net.alpha),
             beta=np.float64(net.beta), N=np.int64(net.N), V=np.asarray(net.V, dtype=np.float64),
             VN=np.asarray(net.VN, dtype=np.float64), meta=np.array(json.dumps(net.meta, sort_keys=True)))
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------------------------------------------
# Acceptance of a weights file: its certificate against stated limits (weights/README.md, "Acceptance limits")

@dataclass(frozen=True)
class AcceptanceLimits:
    """Upper bounds on a certificate (``meta["certificate"]``) for weights the daemon runs without an override.

    Gaps are relative, (J_policy − J_exact) / J_exact (0.01 = 1 %); ``path_deviation_p95_m`` in metres. A
    certificate measured on fewer than ``min_fh_states`` / ``min_rh_states`` states or ``min_rh_steps`` steps is
    too small to certify anything.
    """

    fh_gap_mean: float
    fh_gap_p95: float
    rh_gap_mean: float
    rh_gap_p95: float
    path_deviation_p95_m: float
    min_fh_states: int = 100
    min_rh_states: int = 20
    min_rh_steps: int = 100


#: Limits per preset name (the shipped files pass them with margin; weights/README.md gives the reasons).
ACCEPTANCE_LIMITS: dict[str, AcceptanceLimits] = {
    "paper": AcceptanceLimits(fh_gap_mean=0.001, fh_gap_p95=0.002, rh_gap_mean=0.0025, rh_gap_p95=0.006,
                              path_deviation_p95_m=0.010),
    "reach": AcceptanceLimits(fh_gap_mean=0.02, fh_gap_p95=0.10, rh_gap_mean=0.01, rh_gap_p95=0.02,
                              path_deviation_p95_m=0.040),
}
#: For presets without their own entry (a new or renamed preset): the looser of the two.
DEFAULT_ACCEPTANCE_LIMITS = ACCEPTANCE_LIMITS["reach"]

OVERRIDE_HINT = ("to run it anyway (experiments only) pass --allow-uncertified-weights or set "
                 "planner.allow_uncertified = true")


@dataclass(frozen=True)
class CertificateCheck:
    """One certificate figure against its limit (``value`` None when the certificate lacks it)."""

    name: str
    value: float | None
    limit: float
    unit: str  # "%" (a relative gap, shown ×100) or "mm" (a length in m, shown ×1000)

    @property
    def passed(self) -> bool:
        return self.value is not None and math.isfinite(self.value) and self.value <= self.limit

    def __str__(self) -> str:
        scale = 100.0 if self.unit == "%" else 1000.0
        shown = "missing" if self.value is None else f"{self.value * scale:.3g} {self.unit}"
        return f"{self.name} {shown} {'<=' if self.passed else '>'} {self.limit * scale:.3g} {self.unit}"


@dataclass(frozen=True)
class CertificateVerdict:
    """PASS/FAIL of a weights file's certificate against the limits of its preset.

    Attributes:
        passed: every check passed and nothing is wrong with the certificate itself.
        preset: the preset name the weights were trained for.
        limits_of: the preset whose limits applied, or ``"default"``.
        checks: each figure against its limit.
        problems: what makes the certificate itself unusable (none, too small, unconverged exact solver).
    """

    passed: bool
    preset: str
    limits_of: str
    checks: tuple[CertificateCheck, ...]
    problems: tuple[str, ...]

    @property
    def failed(self) -> tuple[str, ...]:
        """The problems and the failed checks, as text."""
        return self.problems + tuple(str(c) for c in self.checks if not c.passed)

    def advice(self, path: str = "FILE") -> str:
        """What to do about a failed verdict (certify a file without a certificate, else train more)."""
        if not self.checks:
            return f"certify it: jamesd-train --certify {path} --out {path}"
        return (f"train longer (jamesd-train --samples 1e7) or continue from this file with more samples, half of "
                f"them from its own closed loop (jamesd-train --preset {self.preset or 'P'} --init {path} "
                f"--samples 1e6 --rh-fraction 0.5 --lr 3e-4 --lr-final 1e-5 --out NEW.npz)")

    def summary(self) -> str:
        """One line: PASS or FAIL, the preset's limits, and the figures (all of them on PASS, the failures else)."""
        limits = f"the {self.limits_of} limits" if self.limits_of != "default" else \
            f"the default limits (none stated for preset {self.preset!r})"
        if self.passed:
            return f"PASS: certificate within {limits}: " + "; ".join(str(c) for c in self.checks)
        return f"FAIL: certificate outside {limits}: " + "; ".join(self.failed)


def _number(tree: Any, *keys: str) -> float | None:
    for key in keys:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return float(tree) if isinstance(tree, int | float) and not isinstance(tree, bool) else None


def acceptance_limits(preset: str) -> tuple[str, AcceptanceLimits]:
    """(name of the limits that apply, the limits) for a preset name."""
    if preset in ACCEPTANCE_LIMITS:
        return preset, ACCEPTANCE_LIMITS[preset]
    return "default", DEFAULT_ACCEPTANCE_LIMITS


def certificate_verdict(net: Network) -> CertificateVerdict:
    """The verdict of ``net.meta["certificate"]`` against the limits of ``net.meta["preset"]["name"]``."""
    preset_meta = net.meta.get("preset")
    preset = str(preset_meta.get("name", "")) if isinstance(preset_meta, dict) else str(preset_meta or "")
    cert = net.meta.get("certificate")
    limits_of, lim = acceptance_limits(preset)
    if not isinstance(cert, dict) or not cert:
        return CertificateVerdict(False, preset, limits_of, (),
                                  ("no certificate (trained with --no-certify, or not made by jamesd-train)",))
    problems: list[str] = []
    if cert.get("preset") not in (None, preset):
        problems.append(f"the certificate is for preset {cert.get('preset')!r}, the weights for {preset!r}")
    n_fh, n_rh, steps = (_number(cert, "fh", "n"), _number(cert, "rh", "n"), _number(cert, "rh", "steps"))
    if n_fh is None or n_fh < lim.min_fh_states or n_rh is None or n_rh < lim.min_rh_states or \
            steps is None or steps < lim.min_rh_steps:
        problems.append(f"certificate too small (FH {n_fh or 0:g} states, RH {n_rh or 0:g} states x {steps or 0:g} "
                        f"steps; at least {lim.min_fh_states}, {lim.min_rh_states} x {lim.min_rh_steps})")
    if _number(cert, "rh", "solver", "unconverged_solves") or \
            (isinstance(cert.get("fh"), dict) and cert["fh"].get("solver", {}).get("all_converged") is False):
        problems.append("the exact solver did not converge on every state: the certificate measures nothing")
    checks = (
        CertificateCheck("FH gap mean", _number(cert, "fh", "mean_rel_gap"), lim.fh_gap_mean, "%"),
        CertificateCheck("FH gap p95", _number(cert, "fh", "p95_rel_gap"), lim.fh_gap_p95, "%"),
        CertificateCheck("RH gap mean", _number(cert, "rh", "mean_rel_gap"), lim.rh_gap_mean, "%"),
        CertificateCheck("RH gap p95", _number(cert, "rh", "p95_rel_gap"), lim.rh_gap_p95, "%"),
        CertificateCheck("RH path deviation p95", _number(cert, "rh", "path_deviation_m", "p95"),
                         lim.path_deviation_p95_m, "mm"),
    )
    passed = not problems and all(c.passed for c in checks)
    return CertificateVerdict(passed, preset, limits_of, checks, tuple(problems))


def require_certified(net: Network, allow_uncertified: bool = False, source: str = "weights") -> CertificateVerdict:
    """Refuse weights whose certificate fails its limits (or that have none): WeightsError naming the gaps.

    With ``allow_uncertified`` the verdict is returned instead (and logged as a warning), for experiments.
    """
    verdict = certificate_verdict(net)
    if verdict.passed:
        return verdict
    if allow_uncertified:
        import logging

        logging.getLogger("jamesd.planner").warning("%s: running uncertified weights (override given): %s",
                                                    source, verdict.summary())
        return verdict
    raise WeightsError(f"{source}: refused: {verdict.summary()}; {verdict.advice()}; {OVERRIDE_HINT} "
                       "(weights/README.md, Acceptance limits)")
