"""The real daemon on the emulated arm, in simulated time, for the tick, bus-load and soak benchmarks.

:class:`SimulatedRun` is a :class:`jamesd.sim.Simulation` — the daemon, controller, driver and frames of
``jamesd --virtual``, the emulator stepped up to each deadline before the loop's simulated clock jumps there (so
the emulator's cost falls between the ticks, where on the robot the real boards are) — plus what a benchmark
needs: a target schedule, a sniffer bus on the virtual channel that counts every frame, the loop's and the
controller's per-tick phase times, and optional timing wrappers around the CAN bus object's recv/send.
Everything the tick runs is the daemon's code.
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import time
from collections.abc import Callable, Sequence
from types import SimpleNamespace
from typing import Any

import can
import numpy as np

from jamesd.can.busload import frame_bits, worst_case_bits
from jamesd.config import Config, validate
from jamesd.control.controller import CONTROL_PHASES
from jamesd.loop import SimulatedTime, setup_realtime
from jamesd.sim import Simulation

# joint offsets (deg) from the start posture whose hand positions make the target schedule (a visible reach each)
TARGET_POSTURE_OFFSETS_DEG: tuple[tuple[float, ...], ...] = (
    (12.0, 10.0, -10.0, -15.0), (-10.0, 6.0, 12.0, 12.0), (6.0, -10.0, -6.0, 20.0), (0.0, 0.0, 0.0, 0.0))


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for the daemon's Zenoh listen endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def reach_targets(cfg: Config) -> list[np.ndarray]:
    """Hand positions (m) of postures near the start posture (:data:`TARGET_POSTURE_OFFSETS_DEG`)."""
    from jamesd.control.kinematics import ArmKinematics

    kin = ArmKinematics(cfg.robot)
    q0 = np.asarray(cfg.robot.start_q_deg, dtype=float)
    return [np.array(kin.fk(np.radians(q0 + np.asarray(d))), dtype=float) for d in TARGET_POSTURE_OFFSETS_DEG]


def bench_config(period_ms: float = 10.0, command_mode: str = "auto", realtime: bool = False,
                 planner_kind: str | None = None) -> Config:
    """James's defaults for a benchmark run: the period, the RT setup or not, no status line, Zenoh on a free port
    (``planner_kind``: another ``[planner] kind`` than the default)."""
    cfg = Config()
    return validate(dataclasses.replace(
        cfg,
        planner=dataclasses.replace(cfg.planner, kind=planner_kind or cfg.planner.kind),
        loop=dataclasses.replace(cfg.loop, period_ms=period_ms, realtime=realtime, status_interval_s=0.0),
        can=dataclasses.replace(cfg.can, command_mode=command_mode),
        zenoh=dataclasses.replace(cfg.zenoh, listen=(f"tcp/127.0.0.1:{free_port()}",))))


@dataclasses.dataclass
class BusCount:
    """Frames and bits seen on the bus in the measured (simulated) interval."""

    frames: int = 0
    bits: int = 0
    worst_bits: int = 0
    seconds: float = 0.0
    by_id: dict[int, int] = dataclasses.field(default_factory=dict)
    max_period_load_bits_s: float = 0.0  # the busiest co-simulation interval (one loop period), bit/s

    def load(self, bitrate: float, worst: bool = False) -> float:
        """Mean bus load over the interval (fraction of ``bitrate``)."""
        if self.seconds <= 0:
            return math.nan
        return (self.worst_bits if worst else self.bits) / self.seconds / bitrate


class SimulatedRun:
    """One ``jamesd --virtual`` run in simulated time (see the module docstring).

    Args:
        cfg: the configuration (e.g. :func:`bench_config`).
        firmware: emulated boards' generation, ``g1`` or ``g2``.
        ticks: loop ticks to run.
        warmup_ticks: ticks at the start excluded from :attr:`bus` and from :meth:`phase_samples`.
        targets: target positions (m) offered in turn, each for ``hold_s`` of simulated time.
        broadcast_mask: if set, SET_BCAST_POLICY with this mask is sent to every board before the first tick
            (e.g. 0x7F, James's 2009 mask), replacing the driver's.
        instrument: time the CAN bus object's recv/send calls (µs per tick) by wrapping them (≈0.3 µs per call).
        sniff: count the bus's frames (:attr:`bus`). The sniffer is one more receiver on the virtual channel, and
            python-can's ``virtual`` send copies each frame once per receiver: leave it off when timing the tick.
        realtime: the daemon's real-time setup (SCHED_FIFO, mlockall, gc.freeze) before the first tick; the
            emulator then runs as SCHED_OTHER between ticks (it is not part of the daemon's budget, and a FIFO
            process that never sleeps is throttled by the kernel).
    """

    def __init__(self, cfg: Config, firmware: str = "g1", ticks: int = 1000, warmup_ticks: int = 50,
                 targets: Sequence[np.ndarray] | None = None, hold_s: float = 2.0,
                 broadcast_mask: int | None = None, instrument: bool = True, sniff: bool = True,
                 realtime: bool = False) -> None:
        self.cfg = cfg
        self.period_s = cfg.loop.period_ms * 1e-3
        self.ticks = ticks
        self.warmup_ticks = warmup_ticks
        self.targets = list(targets) if targets is not None else reach_targets(cfg)
        self.hold_s = hold_s
        self.broadcast_mask = broadcast_mask
        self.instrument = instrument
        self.realtime = realtime
        self._fifo: os.sched_param | None = None
        clock = SimulatedTime()
        clock.on_sleep(self._to_other)  # before the emulator runs up to the deadline ...
        self.sim = Simulation(cfg, firmware=firmware, timed=True, time_source=clock)
        clock.on_sleep(self._to_fifo)  # ... and back after it
        self.daemon = self.sim.daemon
        self._sniffer = (can.Bus(interface="virtual", channel=self.sim.plant.channel, receive_own_messages=False)
                         if sniff else None)
        self.bus = BusCount()
        n = ticks + 8
        self.control_us = np.zeros((n, len(CONTROL_PHASES)))
        self.bus_rx_ns = [0] * n  # per-tick call times (ns, Python ints: a cheap store in the wrapper)
        self.bus_tx_ns = [0] * n
        self.daemon.observers.append(SimpleNamespace(on_reset=lambda q: None, on_tick=self._on_tick,
                                                     close=lambda **kw: None))
        self.exit_status: int | None = None

    def _to_other(self, _t: float) -> None:
        if self._fifo is not None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    def _to_fifo(self, _t: float) -> None:
        if self._fifo is not None:
            os.sched_setscheduler(0, os.SCHED_FIFO, self._fifo)

    def _on_tick(self, tick: int, inp: Any, out: Any, state: bytes) -> None:
        i = self.daemon.clock.stats.count
        if out is not None and i < len(self.control_us):
            self.control_us[i] = out.phase_us

    def _prepare(self) -> None:
        plant = self.sim.plant
        if self.broadcast_mask is not None:
            for b in self.cfg.robot.boards:
                plant.bus.send(plant.driver.codec.encode("SET_BCAST_POLICY", b, 0, self.broadcast_mask))
        self._drain_sniffer()
        if self.instrument:
            cb = plant.can_bus  # the CanBus the driver's stepping bus delegates to
            cb.recv = timing_wrapper(cb.recv, self.bus_rx_ns, self.daemon.clock.stats)
            cb.send = timing_wrapper(cb.send, self.bus_tx_ns, self.daemon.clock.stats)
        if self.realtime:
            rt = setup_realtime(self.cfg.loop.rt_priority)
            if rt.sched_fifo:
                self._fifo = os.sched_getparam(0)

    def _drain_sniffer(self) -> None:
        while self._sniffer is not None and self._sniffer.recv(0.0) is not None:
            pass

    def _count_frames(self, measured: bool, dt_s: float) -> None:
        bus = self.bus
        period_bits = 0
        if self._sniffer is None:
            return
        while (msg := self._sniffer.recv(0.0)) is not None:
            if not measured:
                continue
            data = bytes(msg.data)
            bits = frame_bits(msg.arbitration_id, data)
            bus.frames += 1
            bus.bits += bits
            bus.worst_bits += worst_case_bits(len(data))
            bus.by_id[msg.arbitration_id] = bus.by_id.get(msg.arbitration_id, 0) + 1
            period_bits += bits
        if measured and dt_s > 0:
            bus.seconds += dt_s
            bus.max_period_load_bits_s = max(bus.max_period_load_bits_s, period_bits / dt_s)

    def run(self) -> SimulatedRun:
        """Run ``ticks`` ticks with the target schedule, then stop the daemon as a signal would; returns self."""
        sim = self.sim
        seq = 0
        try:
            self._prepare()
            for k in range(self.ticks):
                j = int(k * self.period_s // self.hold_s) % len(self.targets)
                if j + 1 != seq:
                    seq = j + 1
                    sim.target(self.targets[j], seq=seq)
                if not sim.step():
                    break
                self._count_frames(k >= self.warmup_ticks, self.period_s)
        finally:
            if self._fifo is not None:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                self._fifo = None
            sim.close()
            if self._sniffer is not None:
                self._sniffer.shutdown()
        self.exit_status = self.daemon.exit_status
        if self.exit_status != 0:
            raise RuntimeError(f"the daemon exited with status {self.exit_status}: {self.daemon.faults}")
        return self

    @property
    def stats(self) -> Any:
        """The loop's statistics (jamesd.loop.LoopStats)."""
        return self.daemon.clock.stats

    def phase_samples(self) -> dict[str, np.ndarray]:
        """Per-tick times (µs) after the warm-up: the loop's phases, the controller's, the bus calls, the total."""
        st = self.stats
        n = min(st.count, st.capacity, self.ticks)
        w = min(self.warmup_ticks, max(0, n - 1))
        ph = st.phase_us[w:n]
        out = {name: ph[:, j].copy() for j, name in enumerate(st.phases)}
        out["total"] = ph.sum(axis=1)
        for j, name in enumerate(CONTROL_PHASES):
            out[name] = self.control_us[w:n, j].copy()
        if self.instrument:
            out["bus_recv"] = np.asarray(self.bus_rx_ns[w:n], dtype=float) * 1e-3
            out["bus_send"] = np.asarray(self.bus_tx_ns[w:n], dtype=float) * 1e-3
        return out


def timing_wrapper(fn: Callable[..., Any], out: list[int], stats: Any) -> Callable[..., Any]:
    """``fn`` wrapped to add its call time (ns) to ``out[stats.count]`` while that index is within ``out``."""
    clock = time.perf_counter_ns
    cap = len(out)

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = clock()
        r = fn(*args, **kwargs)
        t1 = clock()
        i = stats.count
        if i < cap:
            out[i] += t1 - t0
        return r

    return timed


def timer_overhead_ns(calls: int = 20000) -> float:
    """Median extra cost (ns) of one call through :func:`timing_wrapper`, on a no-op function."""
    clock = time.perf_counter_ns

    def noop(*args: Any) -> None:
        return None

    timed = timing_wrapper(noop, [0], SimpleNamespace(count=0))
    per = []
    for _ in range(15):
        t0 = clock()
        for _ in range(calls):
            timed(0.0)
        t1 = clock()
        for _ in range(calls):
            noop(0.0)
        t2 = clock()
        per.append(((t1 - t0) - (t2 - t1)) / calls)
    return float(np.median(per))
