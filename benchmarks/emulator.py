"""Real-time factor of the emulator free-running (4 joints, 2 boards), and where the time of one 1 ms cycle goes.

Usage::

    python benchmarks/emulator.py [--seconds 3] [--repeat 5] [--firmware g1|g2] [--elastic]

The emulator runs on a python-can ``virtual`` bus; a PC bus object on the same channel plays the daemon: every
10 ms it sends its commands, calls ``Emulator.advance(0.01)`` (10 cycles back to back: free-running, as fast as
the emulator can) and drains every frame the boards sent. Scenarios, each after the driver's bring-up (PIDs,
limits, mask, PWM on, CONTROLLER_RUN or G2 control mode) and each repeated (the median reported):

* holding, no broadcasts: firmware cycles and physics only, no bus traffic;
* holding, driver mask: plus the broadcasts the board driver enables (POSITION, PID_VAL, STATUS, VELOCITY);
* holding, James 2009 mask 0x7F: plus every broadcast of James's 2009 setup (CURRENT, PRINT, ...);
* moving, no broadcasts: the daemon's G1 position streaming, one POSITION_MOVE per joint every 10 ms (4 joints,
  ±10° sines), received, executed and followed by the trajectories;
* moving, driver mask: the same with the driver's broadcasts, i.e. the emulator's work under a running daemon.

Columns: ``RTF emu`` is simulated seconds per wall second spent inside ``advance()`` — the emulator's own work:
taking in the received frames, the firmware cycles, the physics and sending its broadcasts; ``RTF emu CPU`` the
same on this thread's CPU time (less sensitive to other processes on a shared machine); ``RTF loop`` the whole
loop including the PC's side (sending the commands and draining the broadcasts, which python-can's ``virtual``
bus makes expensive). A pure-Python calibration loop and the load average are printed too: this machine's speed
and its load from other processes scale every number.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import statistics
import struct
import time
from dataclasses import dataclass

import can
import mujoco

from jamesd.can.frame import Frame
from jamesd.can.tables import load_tables
from jamesd.config import RobotConfig
from jamesd.emulator.emulator import Emulator

ROBOT = RobotConfig()
GOAL_RTF = 50.0  # issue 5: >= 50x real time free-running for 4 joints
_channels = itertools.count()


class _Pc:
    """The PC's end of the virtual bus: commands by name (codes looked up once), sent as jamesd's codec sends them
    (:class:`~jamesd.can.frame.Frame`)."""

    def __init__(self, bus: can.BusABC, gen: str) -> None:
        self.bus = bus
        self.gen = gen
        self._codes = {name: spec.code for name, spec in load_tables().generation(gen).commands.items()}

    def cmd(self, board: int, name: str, axis: int, payload: bytes = b"") -> None:
        code = self._codes[name] | (0x80 if axis else 0)
        self.bus.send(Frame.standard(board, bytes([code]) + payload))

    def drain(self) -> int:
        n = 0
        while self.bus.recv(0) is not None:
            n += 1
        return n


def _setup(gen: str, mask: int, elastic: bool) -> tuple[Emulator, _Pc, can.BusABC]:
    channel = f"bench-emu-{next(_channels)}"
    pc = _Pc(can.Bus(interface="virtual", channel=channel), gen)
    ebus = can.Bus(interface="virtual", channel=channel)
    emu = Emulator(ROBOT, ebus, firmware=gen, elastic=elastic)
    g = load_tables().generation(gen)
    if gen == "g2":
        for b in ROBOT.boards:
            pc.cmd(b, "GET_FIRMWARE_VERSION", 0, bytes(g.can_protocol or (0, 0)))
    for j in ROBOT.joints:
        p = j.pid
        for name, v in (("SET_P_GAIN", p.kp), ("SET_D_GAIN", p.kd), ("SET_I_GAIN", p.ki), ("SET_ILIM_GAIN", p.ilim),
                        ("SET_OFFSET", p.offset), ("SET_SCALE", p.scale), ("SET_TLIM", p.tlim)):
            pc.cmd(j.board, name, j.channel, struct.pack("<h", v))
        lo, hi = sorted((j.ticks(j.q_min), j.ticks(j.q_max)))
        pc.cmd(j.board, "SET_MIN_POSITION", j.channel, struct.pack("<i", round(lo)))
        pc.cmd(j.board, "SET_MAX_POSITION", j.channel, struct.pack("<i", round(hi)))
        pc.cmd(j.board, "SET_BCAST_POLICY", j.channel, struct.pack("<I", mask))
        if gen == "g1":
            pc.cmd(j.board, "ENABLE_PWM_PAD", j.channel)
            pc.cmd(j.board, "CONTROLLER_RUN", j.channel)
        else:
            pc.cmd(j.board, "SET_CONTROL_MODE", j.channel, bytes([g.control_modes["POSITION"]]))
    emu.advance(0.05)
    pc.drain()
    return emu, pc, ebus


@dataclass
class Run:
    """One scenario run: real-time factors and bus traffic."""

    rtf_emu: float  # simulated s per wall s inside Emulator.advance()
    rtf_emu_cpu: float  # simulated s per thread CPU s inside Emulator.advance()
    rtf_loop: float  # simulated s per wall s of the whole loop (PC side included)
    frames_per_s: float  # frames the boards sent per simulated second


def run_scenario(gen: str, mask: int, moving: bool, seconds: float, elastic: bool) -> Run:
    """Run one scenario for ``seconds`` of simulated time in 10 ms steps (the daemon's period)."""
    emu, pc, ebus = _setup(gen, mask, elastic)
    try:
        # ±10° sines at 0.5 Hz around the start posture, one POSITION_MOVE per joint every 10 ms
        streams = [(j, j.ticks(ROBOT.start_q_deg[i]), 10.0 * j.encoder, i) for i, j in enumerate(ROBOT.joints)]
        pack = struct.Struct("<ih").pack
        frames = 0
        emu_wall = emu_cpu = 0.0
        t0 = time.perf_counter()
        for k in range(round(seconds * 100)):
            if moving:
                for j, base, amp, i in streams:
                    target = round(base + amp * math.sin(2 * math.pi * 0.5 * k * 0.01 + i))
                    pc.cmd(j.board, "POSITION_MOVE", j.channel, pack(target, 3000))
            c = time.thread_time()
            w = time.perf_counter()
            emu.advance(0.01)
            emu_wall += time.perf_counter() - w
            emu_cpu += time.thread_time() - c
            frames += pc.drain()
        loop = time.perf_counter() - t0
        return Run(seconds / emu_wall, seconds / emu_cpu, seconds / loop, frames / seconds)
    finally:
        pc.bus.shutdown()
        ebus.shutdown()


def _per_call_us(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def part_costs(gen: str, elastic: bool, n: int = 3000) -> dict[str, float]:
    """Microseconds per call of the pieces of one cycle."""
    emu, pc, ebus = _setup(gen, 0, elastic)
    try:
        board = next(iter(emu.boards.values()))
        arm = emu.arm
        m, d = arm.model, arm.data
        ticks = tuple(arm.encoder_ticks()[:2])
        out: dict[str, float] = {}
        out["one 1 ms cycle (holding, no broadcasts)"] = _per_call_us(lambda: emu._run_cycles(1), n)
        out["firmware, one board (2 axes holding)"] = _per_call_us(lambda: board.tick_1ms(ticks), n)
        j = ROBOT.joints[0]
        far = round(j.ticks(ROBOT.start_q_deg[0]) + 1000 * j.encoder)
        for axis in (0, 1):  # a long move on both axes: the trajectories run throughout the measurement
            board.handle_frame(board.address, bytes([load_tables().generation(gen).command("POSITION_MOVE").code
                                                     | (0x80 if axis else 0)]) + struct.pack("<ih", far, 1))
        out["firmware, one board (2 axes, trajectories running)"] = _per_call_us(lambda: board.tick_1ms(ticks), n)
        out["physics mj_step (1 ms)"] = _per_call_us(lambda: mujoco.mj_step(m, d), n)
        out["encoders (4 joints, ArmPhysics.encoder_ticks)"] = _per_call_us(arm.encoder_ticks, n)
        out["python-can virtual send, one frame"] = _per_call_us(lambda: emu._transmit(0x1B1, bytes(8)), n)
        pc.drain()
        out["bus poll, empty (once per advance call)"] = _per_call_us(emu._drain, n)
        return out
    finally:
        pc.bus.shutdown()
        ebus.shutdown()


def calibration_ns() -> float:
    """ns per iteration of a trivial pure-Python loop (about 15-25 ns on an idle modern core)."""
    n = 1_000_000
    t = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    return (time.perf_counter() - t) / n * 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=5, help="runs per scenario (median reported)")
    ap.add_argument("--firmware", choices=("g1", "g2"), default="g1")
    ap.add_argument("--elastic", action="store_true", help="with the tendon model")
    args = ap.parse_args()
    g = load_tables().generation(args.firmware)
    driver_mask = g.mask("POSITION", "PID_VAL", "STATUS", "VELOCITY")
    scenarios = [
        ("holding, no broadcasts", 0, False),
        (f"holding, driver mask 0x{driver_mask:02X}", driver_mask, False),
        ("holding, James 2009 mask 0x7F", 0x7F, False),
        ("moving (4 x 100 Hz POSITION_MOVE), no broadcasts", 0, True),
        (f"moving (4 x 100 Hz POSITION_MOVE), mask 0x{driver_mask:02X}", driver_mask, True),
    ]
    load = os.getloadavg()
    print(f"emulator benchmark: {args.firmware.upper()} firmware, 2 boards x 2 axes, "
          f"{'elastic' if args.elastic else 'rigid'} arm, {args.seconds:g} s simulated x {args.repeat} runs")
    print(f"machine: {os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; calibration "
          f"{calibration_ns():.1f} ns per pure-Python loop iteration")
    print()
    print(f"{'scenario':<52} {'RTF emu':>8} {'min':>7} {'max':>7} {'emu CPU':>8} {'RTF loop':>9} {'frames/s':>9}"
          f"  goal >= {GOAL_RTF:.0f}x")
    for label, mask, moving in scenarios:
        runs = [run_scenario(args.firmware, mask, moving, args.seconds, args.elastic) for _ in range(args.repeat)]
        rtf = [r.rtf_emu for r in runs]
        med = statistics.median(rtf)
        cpu = statistics.median(r.rtf_emu_cpu for r in runs)
        loop = statistics.median(r.rtf_loop for r in runs)
        fps = statistics.median(r.frames_per_s for r in runs)
        print(f"{label:<52} {med:>7.1f}x {min(rtf):>6.1f}x {max(rtf):>6.1f}x {cpu:>7.1f}x {loop:>8.1f}x {fps:>9.0f}"
              f"  {'met' if med >= GOAL_RTF else 'not met'}")
    print("(RTF emu: simulated s per wall s inside Emulator.advance(): bus intake, firmware, physics, its broadcasts; "
          "emu CPU: the same per thread CPU s; RTF loop: including the PC side, commands and draining)")
    print()
    print(f"{'piece of one cycle':<52} {'us/call':>10}")
    costs = [part_costs(args.firmware, args.elastic) for _ in range(args.repeat)]
    for key in costs[0]:
        print(f"{key:<52} {statistics.median(c[key] for c in costs):>10.2f}")
    end = os.getloadavg()
    print(f"load average after: {end[0]:.2f} {end[1]:.2f} {end[2]:.2f}")


if __name__ == "__main__":
    main()
