"""``jamesd plot DIR [--out OUTDIR]``: the paper's Fig. 7, 8 and 9 from any recording, as PNG files.

* ``fig7_path.png`` — the hand's 3-D path (measured, blue; the planner's reference x*, dashed) and the targets
  (red, numbered in order), with the start marked;
* ``fig8_cartesian.png`` — x, y, z over time: measured, reference and target ("desired"); and the velocities:
  measured (central differences of the measured hand position) and the reference x*dot;
* ``fig9_joints.png`` — the four joint angles with their limits (Table I, from the run's configuration), and the
  joint velocities, measured and commanded, with the ±saturation (``safety.qd_max_deg_s``, 25 °/s).

Reads only the recording (:mod:`jamesd.analysis`): no emulator, no daemon. matplotlib is the optional extra
``jamesd[plot]``; without it the command says so and exits with status 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from jamesd.analysis import Recording, RecordingError, format_summary, hand_velocity, load_recording, summary
from jamesd.analysis import target_segments as _segments

FIGURES: tuple[str, ...] = ("fig7_path.png", "fig8_cartesian.png", "fig9_joints.png")
MISSING_MATPLOTLIB = "jamesd plot needs matplotlib, the optional extra: pip install 'jamesd[plot]'"

C_MEAS = "#1f5fbf"    # measured (blue, as the paper's "neural" trajectory)
C_RAW = "#8fb3e8"     # measured, per tick (light blue, under its moving mean)
C_REF = "#ff8c00"     # planner reference / command
C_TARGET = "#d62728"  # targets ("desired", red)
C_LIMIT = "#555555"


SMOOTH_S = 0.05
"""Measured velocities are also drawn as a centred moving mean over this window (s); per-tick values are noisy
(encoder quantisation, the boards' PID tracking, stick-slip), and drawn faintly underneath."""


def moving_mean(a: np.ndarray, n: int) -> np.ndarray:
    """Centred moving mean of ``a`` [N] or [N, k] along axis 0 over ``n`` samples (shrinking at the ends)."""
    if n <= 1 or a.shape[0] == 0:
        return a.copy()
    kernel = np.ones(n)
    a2 = a.reshape(a.shape[0], -1)
    out = np.empty_like(a2, dtype=float)
    norm = np.convolve(np.ones(a2.shape[0]), kernel, mode="same")
    for j in range(a2.shape[1]):
        out[:, j] = np.convolve(a2[:, j], kernel, mode="same") / norm
    return out.reshape(a.shape)


def _smooth_n(rec: Recording) -> int:
    return max(1, round(SMOOTH_S / rec.period_s))


class PlotError(RuntimeError):
    """The figures cannot be made (no matplotlib, an empty recording); the message says why."""


def _figure_class() -> Any:
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotError(MISSING_MATPLOTLIB) from None
    return Figure


def _title(rec: Recording) -> str:
    run = rec.run
    what = "emulated arm" if run.get("virtual") else "robot"
    return f"{rec.directory.name}: {what}, {rec.config.loop.period_ms:g} ms loop"


NO_TARGET = ("no target in this recording: nothing valid reached the daemon's target key while it ran (a target "
             "payload the daemon rejects is counted in the state's rejected_by), so the arm held its start posture")
"""What ``jamesd plot`` says about a recording without any target."""
NO_TARGET_TITLE = "no target in this recording: the arm held its start posture"
"""The same, in the figures' titles."""
MIN_SPAN_M = 0.01
"""Position axes span at least this much (m), velocity axes this much per second: a held arm's micrometre creep
is drawn as the still line it is, not stretched over the whole axis."""


def has_targets(rec: Recording) -> bool:
    """The recording holds at least one tick with a target."""
    return bool(np.any(np.all(np.isfinite(rec.target), axis=1)))


def _time_label(rec: Recording) -> str:
    return "time since the first target [s]" if has_targets(rec) else "time since the start (no target) [s]"


def _min_span(ax: Any, span: float) -> None:
    """Widen ``ax``'s y range to at least ``span`` around its middle; plain tick labels (no offset)."""
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = (lo + hi) / 2
        ax.set_ylim(mid - span / 2, mid + span / 2)
    ax.ticklabel_format(axis="y", useOffset=False)


def _t0(rec: Recording) -> float:
    """Time origin of the plots: the first tick with a target (else the first tick)."""
    valid = np.flatnonzero(np.all(np.isfinite(rec.target), axis=1))
    return float(rec.t[valid[0]]) if valid.size else float(rec.t[0])


def fig7(rec: Recording) -> Any:
    """Fig. 7: the hand's 3-D path and the targets (a matplotlib Figure)."""
    Figure = _figure_class()
    fig = Figure(figsize=(7.5, 6.5), dpi=110)
    ax = fig.add_subplot(projection="3d")
    act = rec.active & np.all(np.isfinite(rec.x), axis=1)
    x = rec.x[act]
    has_ref = act & np.all(np.isfinite(rec.target), axis=1)
    xr = rec.x_ref[has_ref]
    if xr.size:
        ax.plot(xr[:, 0], xr[:, 1], xr[:, 2], "--", color=C_REF, lw=1.0, label="reference x*")
    ax.plot(x[:, 0], x[:, 1], x[:, 2], color=C_MEAS, lw=2.0, label="hand (measured)")
    if x.size:
        ax.scatter(*x[0], color="black", marker="s", s=40, label="start", depthshade=False)
    segs = _segments(rec)
    if segs:
        p = np.array([s.p for s in segs])
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], color=C_TARGET, s=70, marker="o", label="targets", depthshade=False)
        for k, s in enumerate(segs, 1):
            ax.text(s.p[0], s.p[1], s.p[2], f"  {k}", color=C_TARGET, fontsize=11, fontweight="bold")
    pts = np.vstack([a for a in (x, np.array([s.p for s in segs]).reshape(-1, 3)) if a.size]) if x.size else None
    if pts is not None:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = max(float((hi - lo).max()), 0.02)
        mid = (lo + hi) / 2
        for setter, m in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid, strict=True):
            setter(m - 0.55 * span, m + 0.55 * span)
        ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=9)
    what = "hand path reaching a target that jumps" if segs else "hand path — no target in this recording"
    ax.set_title(f"Fig. 7 — {what}\n" + _title(rec), fontsize=11)
    return fig


def _target_steps(rec: Recording) -> np.ndarray:
    return np.where(np.all(np.isfinite(rec.target), axis=1)[:, None], rec.target, np.nan)


def fig8(rec: Recording) -> Any:
    """Fig. 8: Cartesian positions and velocities over time, reference and measured (a matplotlib Figure)."""
    Figure = _figure_class()
    fig = Figure(figsize=(12, 8), dpi=110, layout="constrained")
    axes = fig.subplots(3, 2, sharex=True)
    t = rec.t - _t0(rec)
    act = rec.active
    tgt = _target_steps(rec)
    v = hand_velocity(rec)
    vs = moving_mean(v[act], _smooth_n(rec))
    targets = has_targets(rec)
    for j, name in enumerate("xyz"):
        ap, av = axes[j, 0], axes[j, 1]
        if targets:
            ap.plot(t[act], tgt[act, j], color=C_TARGET, lw=1.5, drawstyle="steps-post", label="target (desired)")
        ap.plot(t[act], rec.x_ref[act, j], "--", color=C_REF, lw=1.2, label="reference x*")
        ap.plot(t[act], rec.x[act, j], color=C_MEAS, lw=1.6, label="measured")
        ap.set_ylabel(f"{name} [m]")
        av.axhline(0.0, color=C_LIMIT, lw=0.5)
        av.plot(t[act], v[act, j], color=C_RAW, lw=0.6, label="measured, per tick")
        av.plot(t[act], vs[:, j], color=C_MEAS, lw=1.4, label=f"measured, {SMOOTH_S * 1e3:.0f} ms mean")
        av.plot(t[act], rec.xd_ref[act, j], "--", color=C_REF, lw=1.6, label="reference ẋ*")
        av.set_ylabel(f"d{name}/dt [m/s]")
        for a in (ap, av):
            _min_span(a, MIN_SPAN_M)
            a.grid(True, alpha=0.3)
    axes[0, 0].set_title("positions")
    axes[0, 1].set_title("velocities")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[0, 1].legend(loc="best", fontsize=8)
    for a in axes[-1]:
        a.set_xlabel(_time_label(rec))
    fig.suptitle("Fig. 8 — Cartesian positions and velocities of the hand — " + _title(rec)
                 + ("" if targets else "\n" + NO_TARGET_TITLE), fontsize=12)
    return fig


def fig9(rec: Recording) -> Any:
    """Fig. 9: joint positions (with the limits) and velocities (with the ±saturation) (a matplotlib Figure)."""
    Figure = _figure_class()
    robot = rec.config.robot
    n = len(robot.joints)
    fig = Figure(figsize=(12, 2.25 * n), dpi=110, layout="constrained")
    axes = fig.subplots(n, 2, sharex=True, squeeze=False)
    t = rec.t - _t0(rec)
    act = rec.active
    qd_max = rec.config.safety.qd_max_deg_s
    qds = moving_mean(rec.qd_deg_s[act], _smooth_n(rec))
    for i, joint in enumerate(robot.joints):
        ap, av = axes[i, 0], axes[i, 1]
        ap.plot(t[act], rec.q_deg[act, i], color=C_MEAS, lw=1.6, label="measured")
        for lim, lab in ((joint.q_min, "limits"), (joint.q_max, None)):
            ap.axhline(lim, color=C_LIMIT, ls=":", lw=1.2, label=lab)
        q = rec.q_deg[act, i]
        lo = min(joint.q_min, float(np.nanmin(q))) if q.size else joint.q_min
        hi = max(joint.q_max, float(np.nanmax(q))) if q.size else joint.q_max
        pad = 0.05 * (hi - lo)
        ap.set_ylim(lo - pad, hi + pad)
        ap.set_ylabel(f"{joint.name} [deg]")
        av.axhspan(-qd_max, qd_max, color="#2ca02c", alpha=0.06)
        for lim, lab in ((qd_max, f"±{qd_max:g} °/s saturation"), (-qd_max, None)):
            av.axhline(lim, color=C_TARGET, ls="--", lw=1.0, label=lab)
        av.plot(t[act], rec.qd_deg_s[act, i], color=C_RAW, lw=0.6, label="measured, per tick")
        av.plot(t[act], qds[:, i], color=C_MEAS, lw=1.3, label=f"measured, {SMOOTH_S * 1e3:.0f} ms mean")
        av.plot(t[act], rec.qd_cmd_deg_s[act, i], color=C_REF, lw=1.5, label="commanded (safe)")
        av.set_ylim(-1.6 * qd_max, 1.6 * qd_max)
        av.set_ylabel(f"{joint.name} rate [deg/s]")
        for a in (ap, av):
            a.grid(True, alpha=0.3)
    axes[0, 0].set_title("joint positions (model convention, Table I limits)")
    axes[0, 1].set_title("joint velocities")
    axes[0, 0].legend(loc="best", fontsize=8)
    handles, labels = axes[0, 1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9)
    for a in axes[-1]:
        a.set_xlabel(_time_label(rec))
    fig.suptitle("Fig. 9 — joint positions and velocities — " + _title(rec)
                 + ("" if has_targets(rec) else "\n" + NO_TARGET_TITLE), fontsize=12)
    return fig


def write_figures(rec: Recording, out_dir: str | Path) -> list[Path]:
    """Write Fig. 7, 8 and 9 of a loaded recording as PNGs into ``out_dir``; their paths.

    Raises :class:`PlotError` without matplotlib or when the recording has no active tick.
    """
    _figure_class()
    if not rec.active.any():
        raise PlotError(f"{rec.directory}: no tick in which the daemon was active (nothing to plot)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for make, name in zip((fig7, fig8, fig9), FIGURES, strict=True):
        make(rec).savefig(out / name)
        paths.append(out / name)
    return paths


def plot_recording(directory: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write Fig. 7, 8 and 9 of the recording in ``directory`` into ``out_dir`` (default ``DIR/plots``).

    Raises :class:`PlotError` (no matplotlib, no active tick) and :class:`jamesd.analysis.RecordingError` (not a
    readable recording).
    """
    _figure_class()
    return write_figures(load_recording(directory), Path(out_dir) if out_dir is not None else Path(directory) / "plots")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd plot``."""
    ap = argparse.ArgumentParser(prog="jamesd plot", description="The paper's Fig. 7, 8 and 9 from a recording "
                                 "made with jamesd --record DIR (PNG files).")
    ap.add_argument("directory", metavar="DIR", help="the recording directory")
    ap.add_argument("--out", metavar="OUTDIR", help="where the PNGs go (default DIR/plots)")
    ap.add_argument("--quiet", action="store_true", help="do not print the run's summary")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``jamesd plot``: 0 when the three PNGs were written, 1 when they could not be."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        _figure_class()
        rec = load_recording(args.directory)
        paths = write_figures(rec, args.out if args.out is not None else Path(args.directory) / "plots")
    except (PlotError, RecordingError) as exc:
        print(f"jamesd plot: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(format_summary(summary(rec)))
    if not has_targets(rec):
        print(f"note: {NO_TARGET}")
    for p in paths:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
