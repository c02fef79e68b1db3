"""Real-time factor of the emulator free-running (4 joints, 2 boards), and where the time of one 1 ms cycle goes.

Usage::

    python benchmarks/emulator.py [--seconds 3] [--repeat 5] [--firmware g1|g2] [--elastic]

Scenarios (each repeated, the median reported): the boards enabled and holding with no broadcasts, with the
driver's broadcast mask (POSITION, PID_VAL, STATUS, VELOCITY), with James's 2009 mask 0x7F, and moving under
100 Hz position streaming (the daemon's G1 mode). The emulator runs on a python-can ``virtual`` bus with a PC
bus object on the same channel that is drained every 10 ms, as the daemon does. The real-time factor is
simulated seconds per wall second (and, less sensitive to other processes on a shared machine, per second of
this process's CPU time). A pure-Python calibration loop is printed too: this machine's speed (and its load from
other processes) scales every number.
"""

from __future__ import annotations

import argparse
import itertools
import math
import statistics
import struct
import time

import can

from jamesd.can.tables import load_tables
from jamesd.config import RobotConfig
from jamesd.emulator.emulator import Emulator

ROBOT = RobotConfig()
_channels = itertools.count()


def _cmd(bus: can.BusABC, gen: str, board: int, name: str, axis: int, payload: bytes = b"") -> None:
    code = load_tables().generation(gen).command(name).code
    bus.send(can.Message(arbitration_id=board, data=bytes([code | (0x80 if axis else 0)]) + payload,
                         is_extended_id=False))


def _setup(gen: str, mask: int, elastic: bool) -> tuple[Emulator, can.BusABC, can.BusABC]:
    channel = f"bench-emu-{next(_channels)}"
    pc = can.Bus(interface="virtual", channel=channel)
    ebus = can.Bus(interface="virtual", channel=channel)
    emu = Emulator(ROBOT, ebus, firmware=gen, elastic=elastic)
    g = load_tables().generation(gen)
    if gen == "g2":
        for b in ROBOT.boards:
            _cmd(pc, gen, b, "GET_FIRMWARE_VERSION", 0, bytes(g.can_protocol or (0, 0)))
    for j in ROBOT.joints:
        p = j.pid
        for name, v in (("SET_P_GAIN", p.kp), ("SET_D_GAIN", p.kd), ("SET_I_GAIN", p.ki), ("SET_ILIM_GAIN", p.ilim),
                        ("SET_OFFSET", p.offset), ("SET_SCALE", p.scale), ("SET_TLIM", p.tlim)):
            _cmd(pc, gen, j.board, name, j.channel, struct.pack("<h", v))
        lo, hi = sorted((j.ticks(j.q_min), j.ticks(j.q_max)))
        _cmd(pc, gen, j.board, "SET_MIN_POSITION", j.channel, struct.pack("<i", round(lo)))
        _cmd(pc, gen, j.board, "SET_MAX_POSITION", j.channel, struct.pack("<i", round(hi)))
        _cmd(pc, gen, j.board, "SET_BCAST_POLICY", j.channel, struct.pack("<I", mask))
        if gen == "g1":
            _cmd(pc, gen, j.board, "ENABLE_PWM_PAD", j.channel)
            _cmd(pc, gen, j.board, "CONTROLLER_RUN", j.channel)
        else:
            _cmd(pc, gen, j.board, "SET_CONTROL_MODE", j.channel, bytes([g.control_modes["POSITION"]]))
    emu.advance(0.05)
    _drain(pc)
    return emu, pc, ebus


def _drain(bus: can.BusABC) -> int:
    n = 0
    while bus.recv(0) is not None:
        n += 1
    return n


def run_scenario(gen: str, mask: int, moving: bool, seconds: float, elastic: bool) -> tuple[float, float, float]:
    """Real-time factor on the wall clock, on this process's CPU time, and frames per simulated second."""
    emu, pc, ebus = _setup(gen, mask, elastic)
    try:
        j = ROBOT.joints[3]
        base = j.ticks(ROBOT.start_q_deg[3])
        amp = 10.0 * j.encoder  # ±10° elbow sine, 0.5 Hz, streamed as POSITION_MOVE every 10 ms
        frames = 0
        c0 = time.process_time()
        t0 = time.perf_counter()
        for k in range(round(seconds * 100)):
            if moving:
                target = round(base + amp * math.sin(2 * math.pi * 0.5 * k * 0.01))
                _cmd(pc, gen, j.board, "POSITION_MOVE", j.channel, struct.pack("<ih", target, 3000))
            emu.advance(0.01)
            frames += _drain(pc)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        return seconds / wall, seconds / cpu, frames / seconds
    finally:
        pc.shutdown()
        ebus.shutdown()


def part_costs(gen: str, elastic: bool, n: int = 3000) -> dict[str, float]:
    """Microseconds per call of the pieces of one cycle."""
    emu, pc, ebus = _setup(gen, 0, elastic)
    try:
        board = next(iter(emu.boards.values()))
        arm = emu.arm
        ticks = arm.encoder_ticks()
        out: dict[str, float] = {}
        t = time.perf_counter()
        for _ in range(n):
            board.tick_1ms(ticks[:2])
        out["firmware, one board (2 axes holding)"] = (time.perf_counter() - t) / n * 1e6
        t = time.perf_counter()
        for _ in range(n):
            arm.step()
        out["physics mj_step (1 ms)"] = (time.perf_counter() - t) / n * 1e6
        t = time.perf_counter()
        for _ in range(n):
            arm.encoder_ticks()
        out["encoders (4 joints)"] = (time.perf_counter() - t) / n * 1e6
        t = time.perf_counter()
        for _ in range(n):
            emu._transmit(0x1B1, bytes(8))
        out["python-can virtual send, one frame"] = (time.perf_counter() - t) / n * 1e6
        _drain(pc)
        t = time.perf_counter()
        for _ in range(n):
            emu._drain()
        out["bus poll, empty (once per advance call)"] = (time.perf_counter() - t) / n * 1e6
        return out
    finally:
        pc.shutdown()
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
        (f"moving, 100 Hz POSITION_MOVE, mask 0x{driver_mask:02X}", driver_mask, True),
    ]
    print(f"emulator benchmark: {args.firmware.upper()} firmware, 2 boards x 2 axes, "
          f"{'elastic' if args.elastic else 'rigid'} arm, {args.seconds:g} s simulated x {args.repeat} runs")
    print(f"machine calibration: {calibration_ns():.1f} ns per pure-Python loop iteration")
    print()
    print(f"{'scenario':<48} {'RTF median':>10} {'RTF min':>8} {'RTF max':>8} {'RTF CPU':>8} {'frames/s':>9}")
    for label, mask, moving in scenarios:
        runs = [run_scenario(args.firmware, mask, moving, args.seconds, args.elastic) for _ in range(args.repeat)]
        rtf = [r for r, _, _ in runs]
        cpu = statistics.median(c for _, c, _ in runs)
        fps = statistics.median(f for _, _, f in runs)
        print(f"{label:<48} {statistics.median(rtf):>9.1f}x {min(rtf):>7.1f}x {max(rtf):>7.1f}x {cpu:>7.1f}x "
              f"{fps:>9.0f}")
    print("(RTF: simulated s per wall s; RTF CPU: per second of this process's CPU time, less sensitive to the "
          "load of other processes)")
    print()
    print(f"{'piece of one cycle':<48} {'us/call':>10}")
    costs = [part_costs(args.firmware, args.elastic) for _ in range(args.repeat)]
    for key in costs[0]:
        print(f"{key:<48} {statistics.median(c[key] for c in costs):>10.2f}")


if __name__ == "__main__":
    main()
