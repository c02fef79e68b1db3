"""``jamesd-emulator``: James's emulated boards and arm on any python-can interface, in real time.

Examples::

    jamesd-emulator --interface socketcan --channel vcan0
    jamesd-emulator --interface udp_multicast --channel 239.74.163.2 --firmware g2 --faults 'drop=0.01,silent=12@5'

Any CAN tool or a second process (``jamesd --can-interface udp_multicast --can-channel ...``) can then talk to
the boards. The emulator runs one 1 ms cycle per millisecond against absolute deadlines until SIGINT/SIGTERM
(or ``--duration``), printing a status line every ``--status-interval`` seconds. Exit status: 0 after a clean
stop, 2 for bad arguments or a bus that cannot be opened.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import can

from jamesd import config as config_mod
from jamesd.emulator.faults import FaultConfig, FaultSpecError
from jamesd.emulator.firmware import GENERATIONS

if TYPE_CHECKING:
    from jamesd.emulator.emulator import Emulator


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of jamesd-emulator."""
    ap = argparse.ArgumentParser(prog="jamesd-emulator", description=__doc__.split("\n\n")[0].replace("``", ""),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--interface", required=True, help="python-can interface (socketcan, udp_multicast, pcan, ...)")
    ap.add_argument("--channel", required=True, help="python-can channel (vcan0, a multicast group, ...)")
    ap.add_argument("--bitrate", type=int, default=None,
                    help="bit rate passed to the interface (default: the configuration's, 1 Mbit/s)")
    ap.add_argument("--firmware", choices=GENERATIONS, default=None,
                    help="board firmware generation (default: the configuration's robot.firmware, g1 for auto)")
    ap.add_argument("--faults", metavar="SPEC", action="append", default=[],
                    help="faults to inject (repeatable), e.g. 'drop=0.01,delay_ms=2,corrupt=0.001,silent=12@5,"
                         "stuck=q3@2,fault=11:0:overcurrent@3,fault=12:busoff@4' (see docs/emulator.md)")
    ap.add_argument("--config", metavar="FILE", help="jamesd TOML configuration (board map, encoders, start posture)")
    ap.add_argument("--elastic", action="store_true", help="model the tendons as series spring-dampers")
    ap.add_argument("--view", action="store_true", help="open MuJoCo's passive viewer (needs a display)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    ap.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                    help="seconds between status lines (0: none)")
    return ap


def main(argv: Sequence[str] | None = None, stop: threading.Event | None = None) -> int:
    """Run the standalone emulator; returns the exit status. ``stop`` lets a caller end it (tests)."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.duration is not None and args.duration <= 0:
        ap.error("--duration must be > 0")
    try:
        cfg = config_mod.load(args.config)
    except config_mod.ConfigError as exc:
        print(f"jamesd-emulator: {exc}", file=sys.stderr)
        return 2
    fault_text = ",".join(args.faults)
    try:
        faults = FaultConfig.parse(fault_text, tuple(j.name for j in cfg.robot.joints))
    except FaultSpecError as exc:
        print(f"jamesd-emulator: --faults: {exc}", file=sys.stderr)
        return 2
    bitrate = args.bitrate if args.bitrate is not None else cfg.can.bitrate
    firmware = args.firmware or (cfg.robot.firmware if cfg.robot.firmware in GENERATIONS else "g1")
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, bitrate=bitrate)
    except Exception as exc:  # python-can raises many types (CanError, OSError, ImportError, ValueError, ...)
        print(f"jamesd-emulator: cannot open CAN interface {args.interface!r} channel {args.channel!r}: {exc}",
              file=sys.stderr)
        return 2
    from jamesd.emulator.emulator import Emulator

    try:
        emu = Emulator(cfg, bus, firmware=firmware, faults=faults, elastic=args.elastic, view=args.view)
    except ValueError as exc:
        bus.shutdown()
        print(f"jamesd-emulator: {exc}", file=sys.stderr)
        return 2
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    boards = ", ".join(str(b) for b in emu.boards)
    print(f"jamesd-emulator: {firmware.upper()} boards {boards} on {args.interface} {args.channel}"
          f"{' (faults: ' + fault_text + ')' if faults.active else ''}", flush=True)
    reporter = _Reporter(emu, args.status_interval, stop)
    if args.status_interval > 0:
        reporter.start()
    try:
        emu.run(stop, duration_s=args.duration)
    finally:
        stop.set()
        if reporter.is_alive():
            reporter.join(timeout=1.0)
        bus.shutdown()
    s = emu.stats
    print(f"jamesd-emulator: stopped after {emu.now_s:.3f} s simulated: {s.rx} frames in, {s.tx} out, "
          f"{s.late_cycles} late cycles, {s.skipped_ms} ms skipped", flush=True)
    return 0


class _Reporter(threading.Thread):
    """Prints one status line per interval from a sleeping thread (it never spins)."""

    def __init__(self, emu: Emulator, interval: float, stop: threading.Event) -> None:
        super().__init__(name="emulator-status", daemon=True)
        self.emu = emu
        self.interval = interval
        self.stop = stop

    def run(self) -> None:
        emu = self.emu
        t0 = time.monotonic()
        while not self.stop.wait(self.interval):
            s = emu.stats
            q = ", ".join(f"{x:7.2f}" for x in emu.q_deg())
            print(f"t={emu.now_s:8.3f}s (wall {time.monotonic() - t0:8.3f}s) q=[{q}] deg "
                  f"rx={s.rx} tx={s.tx} late={s.late_cycles} skipped={s.skipped_ms}ms", flush=True)


if __name__ == "__main__":
    sys.exit(main())
