"""The daemon: lifecycle, the fixed-rate loop and what it publishes, around a Controller, a Plant and a Link.

What it is given (built by :mod:`jamesd.compose`): a pure :class:`~jamesd.control.controller.Controller`, a
:class:`~jamesd.plant.Plant` (the CAN boards, or the same driver on a virtual bus with the emulated boards behind
it), a :class:`~jamesd.io.link.Link` (Zenoh, or in-process queues), a :class:`~jamesd.loop.RateClock` (real or
simulated time) and observers (the recorder). It never imports the emulator, Zenoh or the bus.

Lifecycle (ros2_control style)::

    unconfigured --configure()--> inactive --activate()--> active --(fault)--> fault
                                                             |                   |
                                                             +--shutdown()--> finalized

* **configure**: the plant's bring-up without enabling (fingerprint, limits, PIDs, broadcasts). A failure is a
  :class:`StartupError` naming what failed; the process exits 1.
* **activate**: the motors enabled holding their position; the controller reset to hold it.
* **active**: one tick per period — read (plant + link) → control (``Controller.update``) → write (the command
  to the plant) → publish (the state message, the observers).
* **fault**: a feedback watchdog (lost feedback, a fault bit, a stall, bus-off, over-temperature), a non-finite
  value found by the controller, a loop stall (more than ``loop.max_stall_periods`` periods between two ticks),
  or an internal error in the tick → the plant is stopped at once, the fault is
  published and logged, and the daemon exits with status 3 after ``loop.fault_linger_s``.
* **finalized**: after SIGTERM/SIGINT, ``{"cmd": "stop"}`` or ``--duration``: the arm is stopped within one
  period, the boards idled and disabled, exit status 0. When the recording is required (``--record-required``)
  and it stops early (a full disk), the arm is stopped the same clean way and the exit status is 4.
"""

from __future__ import annotations

import enum
import logging
import math
import signal
import threading
import time
from collections.abc import Sequence
from typing import Any, Protocol, TextIO

import numpy as np

from jamesd.config import Config, beyond_rating
from jamesd.control.controller import Controller, ControlMode, Result, TickInput, TickOutput
from jamesd.io.link import Link
from jamesd.loop import LoopStats, RateClock, setup_realtime
from jamesd.messages import StateEncoder
from jamesd.plant import Feedback, JointCommand, Plant, PlantError
from jamesd.sdnotify import Notifier

log = logging.getLogger("jamesd")

EXIT_OK = 0
EXIT_STARTUP = 1
EXIT_FAULT = 3
LINK_RT_PRIORITY = 1
"""SCHED_FIFO priority of the link's own threads (Zenoh's subscriber callbacks) once the loop is on SCHED_FIFO: any
real-time priority keeps ordinary processes from preempting a callback that holds the GIL while the loop waits for
it; the lowest keeps the loop (``loop.rt_priority``) and every other real-time thread above them."""
EXIT_RECORDING = 4  # the required recording (--record-required) stopped early: the arm was stopped cleanly
_DEG = 180.0 / math.pi  # rad → deg at the state message's edge


class Mode(enum.StrEnum):
    """Lifecycle states (the ``mode`` field of the state message)."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    FINALIZED = "finalized"


class StartupError(RuntimeError):
    """jamesd could not be configured or activated; the message says what (and which board) failed."""


class Observer(Protocol):
    """Something that watches the loop (the recorder): it must never raise or block; the daemon guards it anyway.

    ``on_tick`` gets the loop's tick index, the tick's controller input and output (None when the tick failed
    with an internal error) and the packed state message of the tick.
    """

    def on_reset(self, q: np.ndarray) -> None: ...
    def on_tick(self, tick: int, inp: TickInput | None, out: TickOutput | None, state: bytes) -> None: ...
    def close(self, **final: Any) -> None: ...


class Recording(Protocol):
    """What the state message says about the recording (the recorder): ``error`` is None while it is written,
    else why it stopped; ``dropped`` counts the ticks and CAN frames it could not write."""

    @property
    def error(self) -> str | None: ...
    @property
    def dropped(self) -> int: ...


def _fmt3(v: Sequence[float] | None) -> str:
    if v is None:
        return "none"
    return "({:+.3f},{:+.3f},{:+.3f})".format(*v)


def _deg(a: np.ndarray) -> list[float]:
    """Joint values (rad, rad/s) as the state message's degrees."""
    return [v * _DEG for v in a.tolist()]


def _vec(a: np.ndarray) -> list[float] | None:
    """A 3-vector for the state message, nil when not computed (NaN)."""
    v = a.tolist()
    return None if math.isnan(v[0]) else v


class Daemon:
    """jamesd: one instance per process. ``run()`` goes through the whole lifecycle and returns the exit status.

    Args:
        cfg: the configuration.
        controller: the control core.
        plant: the arm (configured and enabled by the lifecycle, closed by :meth:`shutdown`).
        link: targets, commands, state (closed by :meth:`shutdown`).
        clock: the loop's rate clock (real or simulated time).
        observers: watchers of every tick (closed by :meth:`shutdown` with the run's final facts).
        notifier: systemd notification (a no-op outside systemd).
        duration_s: stop cleanly after this many seconds of loop (None: until signalled).
        status_out: where the once-a-second status line goes (None: nowhere).
        fault_linger_s: after a fault, keep publishing this long before exiting (s); None: ``loop.fault_linger_s``.
        recording: the recording (``--record``) whose health the state message reports; None: not recording.
        record_required: stop the arm cleanly (exit status 4) when the recording stops early.
    """

    def __init__(self, cfg: Config, controller: Controller, plant: Plant, link: Link, clock: RateClock, *,
                 observers: Sequence[Observer] = (), notifier: Notifier | None = None,
                 duration_s: float | None = None, status_out: TextIO | None = None,
                 fault_linger_s: float | None = None, recording: Recording | None = None,
                 record_required: bool = False) -> None:
        self.cfg = cfg
        self.controller = controller
        self.plant = plant
        self.link = link
        self.clock = clock
        self.observers = list(observers)
        self.recording = recording
        self.record_required = record_required and recording is not None
        self.notifier = notifier or Notifier()
        self.duration_s = duration_s
        self.status_out = status_out
        self.fault_linger_s = cfg.loop.fault_linger_s if fault_linger_s is None else fault_linger_s
        self.period_s = cfg.loop.period_ms * 1e-3
        self.mode = Mode.UNCONFIGURED
        self.faults: list[str] = []
        self.exit_status = EXIT_OK
        self.held = False
        self.observer_errors = 0
        self.realtime: dict[str, Any] = {"sched_fifo": False, "mlockall": False, "gc_frozen": False,
                                         "warnings": ["disabled (--no-rt / loop.realtime = false)"]}
        self.enc = StateEncoder(controller.n)
        self.enc.msg["beyond_rating"] = beyond_rating(cfg) is not None  # said in every state (docs/safety.md)
        self.last_input: TickInput | None = None
        self.last_output: TickOutput | None = None
        self._stop_reason: str | None = None
        self._fault_deadline: float | None = None
        self._status_every = (round(cfg.loop.status_interval_s / self.period_s)
                              if cfg.loop.status_interval_s > 0 else 0)
        self._max_ticks = math.ceil(duration_s / self.period_s) if duration_s is not None else None
        wd = self.notifier.watchdog_interval_s
        self._watchdog_every = max(1, round(wd / self.period_s)) if wd > 0 else 0
        self._ticks = 0
        self.loop_t0_unix: float | None = None  # wall-clock time (time.time()) of the loop's t = 0
        self._max_gap_ns = round(cfg.loop.max_stall_periods * cfg.loop.period_ms * 1e6)  # loop stall bound
        self._prev_wake_ns: int | None = None  # the previous tick's wake-up (clock ns)
        self.max_gap_us = 0.0  # the longest time between two ticks' wake-ups while active (µs)

    # ----------------------------------------------------------------------------------------------------------
    # lifecycle
    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop at its next tick (signal handlers, the stop command, --duration)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    @property
    def stop_reason(self) -> str | None:
        """Why the loop stopped or is stopping (None while running)."""
        return self._stop_reason

    def configure(self) -> None:
        """unconfigured → inactive: the plant's bring-up without enabling; StartupError naming what failed."""
        try:
            self.plant.configure()
        except PlantError as exc:
            raise StartupError(str(exc)) from None
        self.mode = Mode.INACTIVE
        log.info("configured: %s, period %.1f ms; Zenoh listening on %s", self.plant.description,
                 self.cfg.loop.period_ms, ", ".join(self.link.endpoints) or "no endpoint (connect only)")

    def activate(self) -> None:
        """inactive → active: enable the motors holding their position, the controller holding it too."""
        try:
            fb = self.plant.enable(self.clock.now_s())
        except PlantError as exc:
            raise StartupError(str(exc)) from None
        if not np.isfinite(fb.q).all():
            raise StartupError(f"non-finite joint angles after enabling the boards: {fb.q.tolist()}")
        self.controller.reset(fb.q)
        self._notify("on_reset", fb.q)
        self.mode = Mode.ACTIVE
        log.info("active: holding q = %s deg", np.round(np.degrees(fb.q), 2).tolist())

    def run(self) -> int:
        """The whole lifecycle; returns the process exit status (0 clean, 1 start-up error, 3 fault)."""
        self._install_signals()
        try:
            try:
                self.configure()
                if self._stop_reason is None:
                    self.activate()
            except StartupError as exc:
                log.error("start-up failed: %s", exc)
                self.request_stop("start-up failed")
                self.exit_status = EXIT_STARTUP
                return self.exit_status
            if self._stop_reason is None:
                if self.cfg.loop.realtime:
                    rt = setup_realtime(self.cfg.loop.rt_priority)
                    self.realtime = {"sched_fifo": rt.sched_fifo, "mlockall": rt.mlockall,
                                     "gc_frozen": rt.gc_frozen, "warnings": rt.warnings}
                    if rt.sched_fifo:  # the link's threads that take the GIL: not preempted while they hold it
                        self.link.set_realtime(LINK_RT_PRIORITY)
                self.notifier.ready(f"active, {self.cfg.loop.period_ms:g} ms, {self.plant.description}")
                self.loop()
            return self.exit_status
        finally:
            self.shutdown()

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def _on_signal(signum: int, _frame: object) -> None:
            self.request_stop(signal.Signals(signum).name)

        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)

    def shutdown(self) -> None:
        """Stop the arm, idle and disable the boards, close everything → finalized (safe to call twice)."""
        if self.mode == Mode.FINALIZED:
            return
        self.notifier.stopping()
        try:
            self.plant.close()  # zero velocity, settle, idle, PWM off, broadcast mask off, bus released
        except Exception:  # the bus may be gone (unplugged adapter): closing must still finish
            log.exception("stopping the boards failed")
        was_fault = self.mode == Mode.FAULT
        self.mode = Mode.FINALIZED
        self.enc.msg["mode"] = str(self.mode)
        self.enc.msg["faults"] = self.faults
        try:
            self.link.state.publish(self.enc.pack())
            self.link.close()
        except Exception:
            log.exception("closing the link failed")
        for obs in self.observers:
            try:
                obs.close(exit_status=self.exit_status, faults=self.faults, loop=self.loop_summary(),
                          stop_reason=self._stop_reason, fault=was_fault)
            except Exception:
                log.exception("closing an observer failed")
        log.info("finalized (%s)", self._stop_reason or ("fault" if was_fault else "done"))

    def loop_summary(self) -> dict[str, Any]:
        """Loop statistics for the recording and the final log line."""
        st = self.clock.stats
        return {"ticks": st.count, "overruns": st.overruns, "skipped": st.skipped,
                "max_late_us": st.max_late_us, "percentiles_us": st.percentiles(), "realtime": self.realtime,
                "max_gap_us": self.max_gap_us, "observer_errors": self.observer_errors,
                "loop_t0_unix": self.loop_t0_unix,
                "plant": self.plant.facts()}

    # ----------------------------------------------------------------------------------------------------------
    # the loop
    def start_clock(self) -> None:
        """Anchor the loop's deadline grid now (the loop's t = 0); remembers the wall-clock time of that instant."""
        self.clock.start()
        self.loop_t0_unix = time.time()
        self._prev_wake_ns = self.clock.t0_ns

    def loop(self) -> None:
        """Run ticks until a stop is requested, the duration is over, or a fault has lingered."""
        self.start_clock()
        while self.step():
            pass

    def step(self) -> bool:
        """One period: wait for the deadline, run the tick, publish. False when the loop must end."""
        clock = self.clock
        skipped = clock.wait()
        if self._stop_reason is not None and self.mode != Mode.FAULT:  # signalled during the sleep: no more moves
            log.info("stopping: %s", self._stop_reason)
            return False
        self._check_stall()
        done: tuple[TickInput, TickOutput] | None = None
        try:
            done = self._tick(skipped)
        except Exception as exc:  # a bug must not leave the arm moving: stop it and report, like a fault
            log.exception("internal error in the tick")
            if self.mode != Mode.FAULT:
                self._enter_fault(f"internal error: {type(exc).__name__}: {exc}")
            self._fill_fault_state()
        packed = self.enc.pack()
        self._publish(packed)
        self._notify("on_tick", clock.tick, *(done or (None, None)), packed)
        clock.mark(3)
        self._ticks += 1
        if self._status_every and self._ticks % self._status_every == 0:
            self._status_line()
        if self._watchdog_every and self._ticks % self._watchdog_every == 0 and self.mode == Mode.ACTIVE:
            self.notifier.watchdog()
        clock.end_tick()
        return self._keep_going()

    def _check_stall(self) -> None:
        """A loop stall (more than ``loop.max_stall_periods`` periods since the previous tick's wake-up) stops the
        arm: the boards went that long without a command, and the feedback watchdog cannot tell (the feedback is
        fresh again as soon as the loop runs)."""
        clock = self.clock
        prev, self._prev_wake_ns = self._prev_wake_ns, clock.wake_ns
        if prev is None or self.mode != Mode.ACTIVE:  # after a fault the arm is stopped (and stopping takes time)
            return
        gap_ns = clock.wake_ns - prev
        if gap_ns * 1e-3 > self.max_gap_us:
            self.max_gap_us = gap_ns * 1e-3
        if gap_ns > self._max_gap_ns:
            lp = self.cfg.loop
            self._enter_fault(f"loop stall: {gap_ns * 1e-6:.1f} ms between two ticks ({gap_ns / clock.period_ns:.1f} "
                              f"periods of {lp.period_ms:g} ms; limit loop.max_stall_periods = "
                              f"{lp.max_stall_periods:g}): the process was not scheduled in time (real-time "
                              "scheduling, docs/operation.md \"Loop stalls\")")

    def _keep_going(self) -> bool:
        clock = self.clock
        if self.mode == Mode.FAULT:
            if self._fault_deadline is None:
                self._fault_deadline = clock.time_s() + self.fault_linger_s
            return not (clock.time_s() >= self._fault_deadline or self._stop_reason is not None)
        if self.record_required and self._stop_reason is None and self.recording.error is not None:  # type: ignore[union-attr]
            log.error("stopping the arm: the recording is required (--record-required) and it stopped")
            self.exit_status = EXIT_RECORDING
            self.request_stop("the required recording stopped")
        if self._stop_reason is not None:
            log.info("stopping: %s", self._stop_reason)
            return False
        if self._max_ticks is not None and clock.tick >= self._max_ticks:
            self.request_stop(f"duration {self.duration_s:g} s")
            log.info("stopping: %s", self._stop_reason)
            return False
        return True

    def _tick(self, skipped: int) -> tuple[TickInput, TickOutput]:
        clock = self.clock
        now = clock.wake_s
        # -- read
        fb = self.plant.read(now)
        link = self.link
        link.target.poll()
        while (cmd := link.command.poll()) is not None:
            self._on_command(cmd)
        if fb.fault is not None and self.mode != Mode.FAULT:
            self._enter_fault(fb.fault)
        clock.mark(0)
        # -- control
        tgt = link.target
        inp = TickInput(q=fb.q, qd=fb.qd, target=tgt.newest, dt=self.period_s * (1 + skipped),
                        mode=self._control_mode(),
                        target_time=tgt.stamp if tgt.stamp is not None else tgt.received_ns * 1e-9)
        out = self.controller.update(inp)
        self.last_input, self.last_output = inp, out
        if out.fault is not None and self.mode != Mode.FAULT:
            self._enter_fault(out.fault)
        clock.mark(1)
        # -- write: the boards get the joint reference q_cmd as the base of their command
        if self.mode != Mode.FAULT:
            self.plant.write(JointCommand(out.qd_cmd, out.q_cmd), now)
        clock.mark(2)
        self._fill_state(fb, out)
        return inp, out

    def _control_mode(self) -> ControlMode:
        if self.mode == Mode.FAULT:
            return ControlMode.FAULT
        return ControlMode.HELD if self.held else ControlMode.ACTIVE

    def _enter_fault(self, reason: str) -> None:
        """Stop the plant now, record the fault, switch to fault mode (the loop keeps publishing briefly)."""
        self.faults.append(reason)
        self.mode = Mode.FAULT
        self.exit_status = EXIT_FAULT
        log.error("FAULT: %s — stopping the arm", reason)
        try:
            self.plant.stop()
        except Exception:
            log.exception("stopping the boards after the fault failed")
        self.notifier.status(f"FAULT: {reason}")

    def _on_command(self, cmd: str) -> None:
        if cmd == "stop":
            self.request_stop("stop command")
        elif cmd == "hold" and not self.held:
            self.held = True
            log.info("hold: operator command")
        elif cmd == "resume" and self.held:
            self.held = False
            log.info("resume: operator command")

    def _notify(self, event: str, *args: Any) -> None:
        """Hand an event to every observer; one that raises is counted and logged, never propagated."""
        for obs in self.observers:
            try:
                getattr(obs, event)(*args)
            except Exception:
                self.observer_errors += 1
                if self.observer_errors == 1:
                    log.exception("an observer failed (counted in the loop summary; logged once)")

    # ----------------------------------------------------------------------------------------------------------
    # the state message
    def _fill_state(self, fb: Feedback, out: TickOutput) -> None:
        """This tick's state: every field written every tick (nil where nothing was computed or commanded)."""
        m = self.enc.msg
        clock = self.clock
        target = self.link.target
        fault = self.mode == Mode.FAULT
        m["t"] = clock.time_s()
        m["tick"] = clock.tick
        m["mode"] = str(self.mode)
        m["held"] = self.held
        m["result"] = str(out.result)
        m["q"] = _deg(fb.q)
        m["qd"] = _deg(fb.qd)
        m["qd_cmd"] = _deg(out.qd_cmd)
        m["q_cmd"] = None if fault else _deg(out.q_cmd)
        x = _vec(out.x)
        m["x"] = x
        m["x_ref"] = _vec(out.x_ref)
        m["xd_ref"] = _vec(out.xd_ref)
        p = target.newest
        m["target"] = None if p is None else p.tolist()
        m["err"] = None if p is None or x is None else float(math.dist(m["target"], x))
        m["target_seq"] = target.seq if p is not None else None
        m["reachable"] = out.reachable
        m["saturated"] = out.saturated
        m["late_us"] = clock.late_ns * 1e-3
        m["phase_us"] = clock.last_phase_us  # the previous tick's (this one is not finished)
        m["control_us"] = out.phase_us.tolist()
        st = clock.stats
        m["overruns"] = st.overruns
        m["skipped"] = st.skipped
        if target.rejected != m["rejected"]:  # a new histogram only when something was rejected since
            m["rejected"], m["rejected_by"] = target.rejections()
        m["targets"] = target.accepted
        m["commands_rejected"] = self.link.command.rejected
        m["faults"] = self.faults
        rec = self.recording
        if rec is not None:
            m["recording"] = rec.error is None
            m["recording_dropped"] = rec.dropped

    def _fill_fault_state(self) -> None:
        """After an internal error mid-tick: what is really commanded now (nothing), whatever was filled before."""
        m = self.enc.msg
        m["mode"] = str(self.mode)
        m["result"] = str(Result.FAULT)
        m["qd_cmd"] = [0.0] * self.controller.n
        m["q_cmd"] = None
        m["x_ref"] = m["xd_ref"] = None
        m["saturated"] = False
        m["faults"] = self.faults

    def _publish(self, packed: bytes) -> None:
        if self._ticks % self.cfg.zenoh.state_decimation == 0 or self.mode == Mode.FAULT:
            try:
                self.link.state.publish(packed)
            except Exception:
                log.exception("publishing the state failed")

    def _status_line(self) -> None:
        msg = self.enc.msg
        st = self.clock.stats
        n = min(st.count, st.capacity, max(1, round(1.0 / self.period_s)))
        i = st.count % st.capacity
        recent = np.take(st.late_us, range(i - n, i), mode="wrap")
        err = msg["err"]
        line = (f"{msg['t']:7.1f}s {msg['mode']:<8}{' held' if self.held else ''} target {_fmt3(msg['target'])} "
                f"hand {_fmt3(msg['x'])} err {'-' if err is None else f'{err * 1e3:.1f} mm'} "
                f"late {np.median(recent):.0f}/{recent.max():.0f} us (median/max) overruns {st.overruns} "
                f"rejected {msg['rejected']}")
        if msg["reachable"] is False:
            line += " UNREACHABLE"
        if msg["recording"] is False:
            line += " RECORDING STOPPED"
        if self.faults:
            line += f" FAULT {self.faults[-1]}"
        if self.status_out is not None:
            try:
                print(line, file=self.status_out, flush=True)
            except OSError:  # stdout closed (e.g. piped into `head`): stop printing, keep running
                self.status_out = None
        self.notifier.status(line)


__all__ = ["EXIT_FAULT", "EXIT_OK", "EXIT_RECORDING", "EXIT_STARTUP", "Daemon", "LoopStats", "Mode", "Observer",
           "Recording", "StartupError"]
