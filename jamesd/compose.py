"""The composition root: the controller, the plant, the link and the recorder, built from the configuration.

``jamesd`` (:mod:`jamesd.cli`) calls :func:`build_daemon`; the simulated-time harness (:mod:`jamesd.sim`) and
``jamesd replay`` call the same pieces (:func:`load_weights`, :func:`build_controller`), so a recording replays
through exactly the controller the daemon ran. This is the only module that knows ``--virtual`` means the emulator
on the other end of a virtual bus; the daemon sees a :class:`~jamesd.plant.Plant`.

Every failure here is a :class:`~jamesd.daemon.StartupError` naming what failed (exit status 1; a loop period
that does not fit the planner weights is a usage error, :class:`PeriodError`, exit status 2).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from jamesd import __version__
from jamesd.config import Config, beyond_rating
from jamesd.control.controller import Controller, PlannerWeights
from jamesd.control.ik import ReachabilityCheck
from jamesd.control.kinematics import ArmKinematics, KinematicsError
from jamesd.control.warmup import warm_up
from jamesd.daemon import Daemon, StartupError
from jamesd.io.recorder import Recorder, sha256_file
from jamesd.loop import LoopStats, RateClock, SimulatedTime
from jamesd.planner import joint, network
from jamesd.plant import HardwarePlant

if TYPE_CHECKING:
    from jamesd.can.bus import FrameLog


@dataclass
class RunOptions:
    """How this run is wired (from the command line), beyond the configuration.

    Attributes:
        virtual: run against the emulated boards and arm on a python-can virtual bus.
        emulator_firmware: the emulated boards' firmware generation (``g1`` or ``g2``) with ``virtual``.
        emulator_faults: faults injected into the emulator (jamesd.emulator.faults text form) with ``virtual``.
        duration_s: stop cleanly after this many seconds of loop (None = until signalled).
        record_dir: write a recording there (see :mod:`jamesd.io.recorder`).
        record_required: stop the arm cleanly (exit status 4) if the recording stops early (a full disk).
        status_out: where the once-a-second status line goes (None = nowhere).
        argv: the command line, for the recording.
        fault_linger_s: after a fault, keep publishing the fault state this long before exiting (s); None =
            ``loop.fault_linger_s``.
        virtual_channel: the python-can virtual channel of ``virtual`` (None: one of this process's own).
    """

    virtual: bool = False
    emulator_firmware: str = "g1"
    emulator_faults: str | None = None
    duration_s: float | None = None
    record_dir: Path | None = None
    record_required: bool = False
    status_out: TextIO | None = None
    argv: tuple[str, ...] = ()
    fault_linger_s: float | None = None
    virtual_channel: str | None = None


def weights_path(cfg: Config) -> Path | None:
    """The weights file of the configured planner (default: the packaged ``reach`` weights for ``cartesian``,
    ``joint_reach_rh.npz`` for ``joint``); None for ``ik``, which has none."""
    p = cfg.planner
    if p.kind == "joint":
        return Path(p.joint_weights) if p.joint_weights else joint.DEFAULT_WEIGHTS
    if p.kind == "ik":
        return None
    return Path(p.weights) if p.weights else network.DEFAULT_WEIGHTS


class PeriodError(StartupError):
    """The loop period does not divide the planner weights' step dt: a usage error (exit status 2) naming the
    periods that work."""


def periods_for(dt_s: float) -> list[float]:
    """The loop periods (ms) within 5..20 ms that divide the planner step ``dt_s`` (s) into whole ticks."""
    out = []
    for n in range(1, 1 + int(dt_s * 1e3 / 5.0 + 1e-9)):
        ms = dt_s * 1e3 / n
        if 5.0 - 1e-9 <= ms <= 20.0 + 1e-9 and abs(ms - round(ms, 3)) < 1e-9:  # periods a user can type exactly
            out.append(round(ms, 3))
    return out


def _period_error(cfg: Config, dt_s: float, path: Path) -> PeriodError:
    """The usage error for a loop period that does not divide the planner step ``dt_s`` (s) of ``path``."""
    ok = ", ".join(f"{ms:g}" for ms in periods_for(dt_s)) or "none within 5..20 ms"
    return PeriodError(f"loop period {cfg.loop.period_ms:g} ms does not divide the planner step dt = "
                       f"{dt_s * 1e3:g} ms of the weights {path}: use --period-ms (or [loop] period_ms) "
                       f"{ok}, or weights trained with a dt that {cfg.loop.period_ms:g} ms divides")


def load_weights(cfg: Config) -> PlannerWeights:
    """The configured planner's weights, validated against the loop period (and for ``joint`` the arm); None for
    ``ik``; StartupError naming the problem (:class:`PeriodError` when only the period does not fit the weights'
    planner step)."""
    path = weights_path(cfg)
    if path is None:
        return None
    net: joint.JointNetwork | network.Network
    try:
        if cfg.planner.kind == "joint":
            net = joint.load(path)
            joint.check_arm(net, cfg.robot)
        else:
            net = network.load(path)
            network.require_certified(net, cfg.planner.allow_uncertified, str(path))
    except (joint.JointWeightsError, network.WeightsError, OSError) as exc:
        raise StartupError(f"{'joint planner' if cfg.planner.kind == 'joint' else 'planner'} weights: {exc}") from None
    fits = joint.ticks_per_step if cfg.planner.kind == "joint" else network.ticks_per_step
    try:
        fits(net.dt, cfg.loop.period_ms * 1e-3)
    except (joint.JointWeightsError, network.WeightsError):
        raise _period_error(cfg, net.dt, path) from None
    return net


def build_controller(cfg: Config, net: PlannerWeights, hold_s: float, *, timed: bool = True) -> Controller:
    """The controller for ``cfg`` with weights ``net``; ``hold_s`` is the plant's command hold time (s).

    ``timed``: give it the stopwatch for its per-phase times (``time.perf_counter_ns``). StartupError if the
    kinematic model or a gain does not fit the configuration.
    """
    try:
        kin = ArmKinematics(cfg.robot)
    except (KinematicsError, OSError, ValueError) as exc:
        raise StartupError(f"kinematic model: {exc}") from None
    try:
        # the state's `reachable`: a posture inside the configured limits (not the avoidance margin) within 2 mm
        reach = ReachabilityCheck(kin, kin.q_min, kin.q_max)
        return Controller(cfg, net, cfg.loop.period_ms * 1e-3, hold_s, kinematics=kin, reach=reach,
                          stopwatch=time.perf_counter_ns if timed else None)
    except (network.WeightsError, ValueError) as exc:
        raise StartupError(f"controller: {exc}") from None


def open_recorder(cfg: Config, opts: RunOptions, channel: str) -> Recorder | None:
    """The recorder of ``--record DIR`` (None without it); StartupError if the directory cannot be written."""
    if opts.record_dir is None:
        return None
    weights = weights_path(cfg)
    try:
        return Recorder(opts.record_dir, cfg, {
            "argv": list(opts.argv), "version": __version__, "virtual": opts.virtual,
            "period_ms": cfg.loop.period_ms, "planner": cfg.planner.kind,
            "weights": None if weights is None else str(weights),
            "weights_sha256": None if weights is None else sha256_file(weights),
            "can": {"interface": "virtual" if opts.virtual else cfg.can.interface, "channel": channel},
        }, can_channel=channel)
    except OSError as exc:
        raise StartupError(f"cannot write the recording in {opts.record_dir}: {exc}") from None


def open_plant(cfg: Config, opts: RunOptions, can_log: FrameLog | None, time_source: SimulatedTime | None = None,
               **emulator_options: object) -> HardwarePlant:
    """The CAN boards (``cfg.can``), or with ``opts.virtual`` the emulated ones on a virtual bus (on
    ``time_source``, with ``emulator_options`` for :class:`jamesd.emulator.emulator.Emulator`); every frame is
    handed to ``can_log`` (the recorder's, or None)."""
    from jamesd.can.bus import BusError, open_bus

    if opts.virtual:
        from jamesd.emulator.plant import EmulatedPlant

        try:
            return EmulatedPlant(cfg, firmware=opts.emulator_firmware, faults=opts.emulator_faults, can_log=can_log,
                                 channel=opts.virtual_channel, time_source=time_source, **emulator_options)
        except (ValueError, BusError) as exc:
            raise StartupError(f"emulator: {exc}") from None
    try:
        return HardwarePlant(open_bus(cfg.can, log=can_log), cfg)
    except BusError as exc:
        raise StartupError(str(exc)) from None


def build_daemon(cfg: Config, opts: RunOptions) -> Daemon:
    """``jamesd``: the daemon on the real clock with Zenoh, the recorder and the CAN (or emulated) boards.

    Everything that can fail before the bring-up fails here, with a StartupError, in the order a user fixes
    things: weights, kinematics, recording directory, bus, Zenoh. What was opened is closed again on failure.
    """
    from jamesd.io.zenoh import ZenohIO, ZenohSetupError

    if (excess := beyond_rating(cfg)) is not None:
        logging.getLogger("jamesd").warning("safety: %s — experiments only, the arm is not rated for this", excess)
    net = load_weights(cfg)
    period_s = cfg.loop.period_ms * 1e-3
    recorder = open_recorder(cfg, opts, "virtual" if opts.virtual else cfg.can.channel)
    plant = None
    try:
        plant = open_plant(cfg, opts, recorder.can_log if recorder else None)
        controller = build_controller(cfg, net, plant.hold_s)
        t0 = time.perf_counter()
        ticks = warm_up(lambda: build_controller(cfg, net, plant.hold_s), period_s)
        logging.getLogger("jamesd").info("controller warm-up: %d ticks of a throwaway controller in %.3f s (the "
                                         "numerical libraries' first calls, before the real-time setup)", ticks,
                                         time.perf_counter() - t0)
        try:
            link = ZenohIO(cfg.zenoh)
        except ZenohSetupError as exc:
            raise StartupError(str(exc)) from None
    except BaseException:
        if plant is not None:
            plant.close()
        if recorder is not None:
            recorder.close(exit_status=1, faults=[], stop_reason="start-up failed")
        raise
    clock = RateClock(period_s, stats=LoopStats())
    return Daemon(cfg, controller, plant, link, clock, observers=[recorder] if recorder else [],
                  duration_s=opts.duration_s, status_out=opts.status_out, fault_linger_s=opts.fault_linger_s,
                  recording=recorder, record_required=opts.record_required)


def run(cfg: Config, opts: RunOptions) -> int:
    """Build the daemon and run it; the process exit status (1 when it cannot be built)."""
    import logging

    log = logging.getLogger("jamesd")
    try:
        d = build_daemon(cfg, opts)
    except PeriodError as exc:
        log.error("configuration error: %s", exc)
        return 2
    except StartupError as exc:
        log.error("start-up failed: %s", exc)
        return 1
    status = d.run()
    summary = d.loop_summary()
    if summary["ticks"]:
        log.info("loop: %d ticks, %d overruns, %d periods skipped, max lateness %.0f us, longest time between "
                 "ticks %.1f ms", summary["ticks"], summary["overruns"], summary["skipped"], summary["max_late_us"],
                 summary["max_gap_us"] * 1e-3)
    return status
