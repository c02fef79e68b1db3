"""The fixed-rate loop clock: absolute deadlines, real-time setup, lateness / phase / overrun statistics.

The clock keeps a grid of absolute deadlines ``t0 + k * period`` on CLOCK_MONOTONIC and sleeps to each one with
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ...)`` (through ctypes; CPython 3.11 has no binding). Sleeping to
an absolute time never drifts: a late wake-up does not push the following deadlines back. When a tick's work (or a
late wake-up) runs past the next deadline, the periods already gone are *skipped*: the clock moves to the first
deadline still in the future, counts the overrun and the skipped periods, and never runs ticks back to back to
catch up (no burst).

All times are integer nanoseconds of CLOCK_MONOTONIC (``time.monotonic_ns``) unless a name says ``_us`` or ``_s``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

CLOCK_MONOTONIC = 1  # linux/time.h; the clock of time.monotonic_ns
TIMER_ABSTIME = 1
MCL_CURRENT = 1
MCL_FUTURE = 2

PHASES: tuple[str, ...] = ("read", "control", "write", "publish")
"""The phases of one tick, in order: read the plant and the link, the controller's update, write the command to the
plant, publish (state message, observers)."""


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_libc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                                         ctypes.POINTER(_Timespec)]
        libc.clock_nanosleep.restype = ctypes.c_int
        return libc
    except (OSError, AttributeError):
        return None


_LIBC = _load_libc()


class AbsoluteSleeper:
    """Sleep until an absolute CLOCK_MONOTONIC time (ns), with clock_nanosleep when libc has it.

    The fallback (no libc) is ``time.sleep`` of the remaining time, which is relative and therefore slightly
    late on average, but still never drifts because the caller's deadlines are absolute.
    """

    def __init__(self, use_libc: bool = True) -> None:
        self._ts = _Timespec()
        self._ref = ctypes.byref(self._ts)
        self._fn = _LIBC.clock_nanosleep if (use_libc and _LIBC is not None) else None

    @property
    def absolute(self) -> bool:
        """True when the sleep is a real TIMER_ABSTIME clock_nanosleep."""
        return self._fn is not None

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at (or just after) ``deadline_ns``; returns at once if it has passed."""
        fn = self._fn
        if fn is None:
            rem = deadline_ns - time.monotonic_ns()
            if rem > 0:
                time.sleep(rem * 1e-9)
            return
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(deadline_ns, 1_000_000_000)
        while True:
            rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ref, None)
            if rc != errno.EINTR:  # 0 or a real error; a signal (EINTR) just resumes the same absolute sleep
                return


class SimulatedTime:
    """A simulated CLOCK_MONOTONIC (ns): it moves only when someone sleeps on it (deterministic runs).

    Usable wherever the loop takes a clock and a sleeper: ``RateClock(period, clock_ns=t.now_ns, sleeper=t)``.
    Callbacks registered with :meth:`on_sleep` run before each jump with the time slept to, so a co-simulated
    plant (the emulator) can run up to it: its cost then falls outside the loop's ticks, as a real arm's does.
    """

    def __init__(self, start_ns: int = 0) -> None:
        self._ns = int(start_ns)
        self._on_sleep: list[Callable[[float], None]] = []

    def now_ns(self) -> int:
        """The simulated time (ns)."""
        return self._ns

    def now(self) -> float:
        """The simulated time (s)."""
        return self._ns * 1e-9

    def on_sleep(self, fn: Callable[[float], None]) -> None:
        """Call ``fn(t_s)`` before every jump forward to ``t_s`` (s)."""
        self._on_sleep.append(fn)

    def sleep_until(self, deadline_ns: int) -> None:
        """Jump to ``deadline_ns`` (no-op if it has passed)."""
        if deadline_ns > self._ns:
            for fn in self._on_sleep:
                fn(deadline_ns * 1e-9)
            self._ns = int(deadline_ns)

    def sleep(self, seconds: float) -> None:
        """Jump forward by ``seconds`` (s)."""
        self.sleep_until(self._ns + max(0, round(seconds * 1e9)))


@dataclass
class RealtimeReport:
    """What :func:`setup_realtime` managed to do; ``warnings`` explains each step that was not permitted."""

    sched_fifo: bool = False
    mlockall: bool = False
    gc_frozen: bool = False
    warnings: list[str] = field(default_factory=list)


def setup_realtime(priority: int, *, lock_memory: bool = True, fifo: bool = True) -> RealtimeReport:
    """SCHED_FIFO at ``priority``, mlockall(MCL_CURRENT|MCL_FUTURE) and gc.freeze(), each when permitted.

    Call it once, after start-up (imports, configuration, bring-up) and before the loop: ``gc.freeze`` moves
    every object alive now out of the collector's reach, so a full collection (≈15 ms for this heap) never runs
    over them inside a tick. ``mlockall`` locks every mapped library and reserved buffer (measured ≈410 MiB
    resident on the boards, 460 MiB with the emulator: docs/operation.md "Memory").
    A step that is not permitted logs a warning and is reported; it never fails the start-up.
    """
    rep = RealtimeReport()
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            rep.sched_fifo = True
        except (PermissionError, OSError, AttributeError) as exc:
            rep.warnings.append(f"SCHED_FIFO priority {priority} not permitted ({exc}); running SCHED_OTHER")
    if lock_memory:
        if _LIBC is None:
            rep.warnings.append("mlockall unavailable (no libc)")
        elif _LIBC.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            rep.mlockall = True
        else:
            err = ctypes.get_errno()
            rep.warnings.append(f"mlockall failed ({os.strerror(err)}); raise LimitMEMLOCK / ulimit -l")
    gc.collect()
    gc.freeze()
    rep.gc_frozen = True
    for w in rep.warnings:
        log.warning("real-time setup: %s", w)
    return rep


def process_threads() -> dict[int, str]:
    """This process's threads, native id → name (``/proc/self/task/*/comm``); empty where /proc is absent."""
    out: dict[int, str] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                out[int(tid)] = f.read().strip()
        except (OSError, ValueError):  # the thread ended meanwhile
            continue
    return out


def set_thread_fifo(tid: int, priority: int) -> bool:
    """Put one thread of this process (native id) on SCHED_FIFO ``priority``; False when not permitted or gone.

    Threads it creates afterwards inherit the policy (pthread's default, PTHREAD_INHERIT_SCHED)."""
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        return False
    return True


class Throttle:
    """Allow one event per ``interval_s`` and count the ones suppressed in between (for throttled warnings)."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self.interval_ns = int(interval_s * 1e9)
        self._next_ns = 0
        self.suppressed = 0

    def ready(self, now_ns: int) -> int:
        """-1 when this event must be suppressed, else the number of events suppressed since the last one."""
        if now_ns < self._next_ns:
            self.suppressed += 1
            return -1
        self._next_ns = now_ns + self.interval_ns
        n, self.suppressed = self.suppressed, 0
        return n


class LoopStats:
    """Per-tick wake lateness and phase times in preallocated ring buffers, plus overrun counters.

    ``late_us[i]`` and ``phase_us[i, p]`` hold the most recent ``capacity`` ticks (index ``tick % capacity``).
    """

    def __init__(self, capacity: int = 1 << 16, phases: tuple[str, ...] = PHASES) -> None:
        self.capacity = capacity
        self.phases = phases
        self.late_us = np.zeros(capacity)
        self.phase_us = np.zeros((capacity, len(phases)))
        self.count = 0          # ticks recorded
        self.overruns = 0       # ticks that ended after the next deadline
        self.skipped = 0        # deadlines skipped (never run), summed over overruns
        self.max_late_us = 0.0

    def percentiles(self, qs: tuple[float, ...] = (50.0, 99.0, 99.9)) -> dict[str, dict[str, float]]:
        """Lateness and phase-time percentiles (µs) over the buffered ticks."""
        n = min(self.count, self.capacity)
        out: dict[str, dict[str, float]] = {}
        if n == 0:
            return out
        out["late"] = {f"p{q:g}": float(np.percentile(self.late_us[:n], q)) for q in qs}
        out["late"]["max"] = float(self.late_us[:n].max())
        for j, name in enumerate(self.phases):
            col = self.phase_us[:n, j]
            out[name] = {f"p{q:g}": float(np.percentile(col, q)) for q in qs}
        return out


class RateClock:
    """A fixed-rate clock on absolute deadlines.

    Usage::

        clock = RateClock(period_s)
        clock.start()
        while running:
            missed = clock.wait()     # sleep to the next deadline; periods skipped since the last tick
            ...                       # clock.mark(p) after each phase p
            clock.end_tick()

    Attributes after :meth:`wait`: ``tick`` (the index of this deadline on the grid, counting skipped ones),
    ``deadline_ns``, ``wake_ns``, ``late_ns`` (wake - deadline); after :meth:`end_tick`: ``last_phase_us`` (the
    completed tick's phase times, µs, a list also stored in ``stats.phase_us``).
    """

    def __init__(self, period_s: float, *, stats: LoopStats | None = None, warn_interval_s: float = 1.0,
                 sleeper: AbsoluteSleeper | SimulatedTime | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 stopwatch: Callable[[], int] | None = None) -> None:
        if not period_s > 0:
            raise ValueError(f"period must be > 0 s, not {period_s}")
        self.period_ns = round(period_s * 1e9)
        self.stats = stats or LoopStats()
        self._sleeper = sleeper or AbsoluteSleeper()
        self._now = clock_ns
        self._watch = stopwatch or clock_ns  # times the phases (a simulated clock does not move inside a tick)
        self._warn = Throttle(warn_interval_s)
        self.t0_ns = 0
        self.tick = -1
        self.deadline_ns = 0
        self.wake_ns = 0
        self.late_ns = 0
        self._mark_ns = 0
        self._row = self.stats.phase_us[0]
        # this tick's phase times (µs) in a Python list, copied into the stats row by end_tick: a list store in
        # mark() costs far less than a numpy one, and mark() runs inside the phases it times
        self._marks = [0.0] * len(self.stats.phases)
        self.last_phase_us: list[float] = list(self._marks)  # the phases (µs) of the last completed tick

    def start(self, t0_ns: int | None = None) -> None:
        """Anchor the grid: the first deadline is one period after ``t0_ns`` (default now)."""
        self.t0_ns = self._now() if t0_ns is None else t0_ns
        self.deadline_ns = self.t0_ns
        self.tick = 0

    def now_s(self) -> float:
        """The clock's time now (s, its own scale: CLOCK_MONOTONIC or the simulated time)."""
        return self._now() * 1e-9

    def time_s(self) -> float:
        """Seconds since :meth:`start` (monotonic)."""
        return (self._now() - self.t0_ns) * 1e-9

    def wait(self) -> int:
        """Sleep to the next deadline and return the number of periods skipped since the previous tick."""
        nxt = self.deadline_ns + self.period_ns
        now = self._now()
        skipped = 0
        if now >= nxt:  # the previous tick (work or a late wake) ran past this deadline: skip to the future grid
            skipped = (now - nxt) // self.period_ns + 1
            nxt += skipped * self.period_ns
            st = self.stats
            st.overruns += 1
            st.skipped += skipped
            sup = self._warn.ready(now)
            if sup >= 0:
                row = self._row  # the tick that overran: wake lateness and its phases
                phases = ", ".join(f"{n} {row[k] * 1e-3:.2f}" for k, n in enumerate(st.phases))
                log.warning("loop overrun: tick %d ended %.2f ms after its deadline, %d period(s) skipped "
                            "(late %.2f ms; phases ms: %s; %d overruns total%s)", self.tick,
                            (now - self.deadline_ns - self.period_ns) * 1e-6, skipped, self.late_ns * 1e-6, phases,
                            st.overruns, f", {sup} similar warnings suppressed" if sup else "")
        self._sleeper.sleep_until(nxt)
        wake = self._now()
        self.tick += 1 + skipped
        self.deadline_ns = nxt
        self.wake_ns = wake
        self.late_ns = wake - nxt
        st = self.stats
        i = st.count % st.capacity
        late_us = self.late_ns * 1e-3
        st.late_us[i] = late_us
        if late_us > st.max_late_us:
            st.max_late_us = late_us
        self._row = st.phase_us[i]
        self._mark_ns = self._watch()
        return skipped

    @property
    def wake_s(self) -> float:
        """This tick's wake-up time on the clock (s): the ``now`` the loop gives the plant."""
        return self.wake_ns * 1e-9

    def mark(self, phase: int) -> None:
        """Record the time since the previous mark (or the wake-up) as phase ``phase`` of this tick (stopwatch)."""
        now = self._watch()
        self._marks[phase] = (now - self._mark_ns) * 1e-3
        self._mark_ns = now

    def end_tick(self) -> None:
        """Close the tick's statistics row (its phase times become ``last_phase_us``)."""
        marks = self._marks
        self._row[:] = marks
        self.last_phase_us = marks
        self._marks = [0.0] * len(marks)
        self.stats.count += 1
