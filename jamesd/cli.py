"""``jamesd``: the control daemon's command line.

    jamesd --can can0                       # on the robot (SocketCAN)
    jamesd --virtual                        # against the in-process emulator (no hardware)
    jamesd --can-interface pcan --can-channel PCAN_USBBUS1 --config /etc/jamesd/config.toml

Every flag overrides the matching key of ``--config FILE`` (TOML; ``jamesd --print-config`` shows every key with
its value). Exit status: 0 clean stop, 1 start-up error (the message names what failed), 2 bad command line or
configuration, 3 stopped on a fault, 4 stopped because the required recording (``--record-required``) stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from jamesd import __version__
from jamesd.config import Config, ConfigError, LoopConfig, ZenohConfig, load, validate
from jamesd.io.recorder import config_to_toml

EXIT_USAGE = 2
PACKAGED_PERIODS = "5, 10 or 20"
"""The loop periods (ms) the packaged planner weights (dt = 20 ms) work with (a test checks them)."""


TOOLS: tuple[str, ...] = ("plot", "replay", "export", "decode")
"""``jamesd TOOL ...``: the tools for a recording, dispatched by :func:`main` before the daemon's options."""
USAGE = ("jamesd [--can IFACE | --can-interface NAME --can-channel CH | --virtual] [options]\n"
         "       jamesd plot DIR | replay DIR | export DIR OUT.mcap | decode LOG   (a recording's tools; "
         "jamesd TOOL --help)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd``."""
    ap = argparse.ArgumentParser(
        prog="jamesd", usage=USAGE,
        description="Real-time control daemon for the left arm of IIT's humanoid robot James.",
        epilog="Exit status: 0 clean stop, 1 start-up error, 2 usage/configuration error, 3 stopped on a fault, "
               "4 stopped because the required recording (--record-required) stopped. "
               "`jamesd plot DIR [--out OUTDIR]` draws the paper's Fig. 7-9 from a --record directory; "
               "`jamesd replay DIR [--weights F] [--config F]` replays its controller ticks; "
               "`jamesd export DIR OUT.mcap` writes it as MCAP for Foxglove; "
               "`jamesd decode LOG` prints a candump log (or a --record directory's) one readable line per frame.")
    hw = ap.add_mutually_exclusive_group()
    hw.add_argument("--can", metavar="IFACE", help="SocketCAN interface (e.g. can0) at 1 Mbit/s")
    hw.add_argument("--can-interface", metavar="NAME",
                    help="any python-can interface (pcan, kvaser, slcan, udp_multicast, virtual, ...)")
    hw.add_argument("--virtual", action="store_true",
                    help="in-process emulator of the boards and the arm on a python-can virtual bus")
    ap.add_argument("--can-channel", metavar="CH", help="python-can channel (with --can-interface)")
    ap.add_argument("--firmware", choices=("g1", "g2"), default="g1",
                    help="firmware generation of the emulated boards with --virtual (default g1)")
    ap.add_argument("--emulator-faults", metavar="SPEC",
                    help="with --virtual: faults injected into the emulator, e.g. 'silent=12@5,drop=0.01' "
                         "(see jamesd.emulator.faults)")
    ap.add_argument("--config", metavar="FILE", help="TOML configuration (unknown or invalid keys are rejected)")
    ap.add_argument("--print-config", action="store_true",
                    help="print the resolved configuration as TOML and exit")
    ap.add_argument("--period-ms", type=float, metavar="MS",
                    help="control period (ms): within 5..20 ms and dividing the planner weights' step dt into "
                         f"whole ticks: {PACKAGED_PERIODS} ms with the packaged weights (dt = 20 ms); default "
                         f"{LoopConfig().period_ms:g}. Another period is a usage error (exit status 2) naming "
                         "those that work")
    ap.add_argument("--max-stall-periods", type=float, metavar="N",
                    help="the longest time between two ticks, in loop periods, before the arm is stopped as on a "
                         f"fault (a loop stall; default {LoopConfig().max_stall_periods:g}, at least 2; "
                         "[loop] max_stall_periods)")
    ap.add_argument("--weights", metavar="FILE", help="planner weights (.npz; default: the packaged reach_rh.npz)")
    ap.add_argument("--allow-uncertified-weights", action="store_true",
                    help="run weights whose certificate fails the acceptance limits (weights/README.md), or has none")
    ap.add_argument("--duration", type=float, metavar="S", help="stop cleanly after S seconds")
    ap.add_argument("--record", metavar="DIR", help="record the CAN log, the state stream, config and weights hash "
                    "(a full disk ends the recording, never the control: see --record-required)")
    ap.add_argument("--record-required", action="store_true",
                    help="with --record: stop the arm cleanly (exit status 4) if the recording stops early")
    ap.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT",
                    help=f"Zenoh endpoint to listen on (repeatable; default {', '.join(ZenohConfig().listen)})")
    ap.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                    help="Zenoh endpoint to connect to, e.g. a router (repeatable)")
    ap.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file (routers, TLS, ACL)")
    ap.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO / mlockall / gc.freeze")
    ap.add_argument("--no-status", action="store_true", help="no once-a-second status line on stdout")
    ap.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                    help="log level on stderr (default info)")
    ap.add_argument("--version", action="version", version=f"jamesd {__version__}")
    return ap


def resolve_config(args: argparse.Namespace) -> Config:
    """The configuration file (or the defaults) with the command-line overrides applied, validated."""
    cfg = load(args.config)
    can_cfg = cfg.can
    if args.can:
        can_cfg = dataclasses.replace(can_cfg, interface="socketcan", channel=args.can)
    elif args.can_interface:
        can_cfg = dataclasses.replace(can_cfg, interface=args.can_interface,
                                      channel=args.can_channel if args.can_channel is not None else can_cfg.channel)
    elif args.can_channel is not None:
        can_cfg = dataclasses.replace(can_cfg, channel=args.can_channel)
    loop = cfg.loop
    if args.period_ms is not None:
        loop = dataclasses.replace(loop, period_ms=args.period_ms)
    if args.max_stall_periods is not None:
        loop = dataclasses.replace(loop, max_stall_periods=args.max_stall_periods)
    if args.no_rt:
        loop = dataclasses.replace(loop, realtime=False)
    if args.no_status:
        loop = dataclasses.replace(loop, status_interval_s=0.0)
    planner = cfg.planner
    if args.weights:
        planner = dataclasses.replace(planner, weights=str(Path(args.weights).resolve()))
    if args.allow_uncertified_weights:
        planner = dataclasses.replace(planner, allow_uncertified=True)
    zc = cfg.zenoh
    if args.zenoh_config:
        zc = dataclasses.replace(zc, config_file=args.zenoh_config, listen=())
    if args.zenoh_listen:
        zc = dataclasses.replace(zc, listen=tuple(args.zenoh_listen))
    if args.zenoh_connect:
        zc = dataclasses.replace(zc, connect=tuple(args.zenoh_connect))
    return validate(dataclasses.replace(cfg, can=can_cfg, loop=loop, planner=planner, zenoh=zc))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jamesd`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["plot"]:  # `jamesd plot DIR`: the figures of a recording (jamesd.plot)
        from jamesd.plot import main as plot_main

        return plot_main(argv[1:])
    if argv[:1] == ["export"]:  # `jamesd export DIR OUT.mcap`: a recording as MCAP for Foxglove (jamesd.view.export)
        from jamesd.view.export import main as export_main

        return export_main(argv[1:])
    if argv[:1] == ["replay"]:  # `jamesd replay DIR`: a recording's ticks through the controller (jamesd.replay)
        from jamesd.replay import main as replay_main

        return replay_main(argv[1:])
    if argv[:1] == ["decode"]:  # `jamesd decode LOG`: a candump log, one readable line per frame (jamesd.can.decode)
        from jamesd.can.decode import main as decode_main

        return decode_main(argv[1:])
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.can_channel is not None and (args.can or args.virtual):
        ap.error("--can-channel goes with --can-interface (use --can IFACE for SocketCAN)")
    if args.emulator_faults and not args.virtual:
        ap.error("--emulator-faults goes with --virtual")
    if args.record_required and not args.record:
        ap.error("--record-required goes with --record DIR")
    if args.duration is not None and not args.duration > 0:
        ap.error("--duration must be > 0 seconds")
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = resolve_config(args)
    except ConfigError as exc:
        print(f"jamesd: configuration error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.emulator_faults:
        from jamesd.emulator.faults import FaultConfig, FaultSpecError

        try:
            FaultConfig.parse(args.emulator_faults, tuple(j.name for j in cfg.robot.joints))
        except FaultSpecError as exc:
            print(f"jamesd: --emulator-faults: {exc}", file=sys.stderr)
            return EXIT_USAGE
    if args.print_config:
        sys.stdout.write(config_to_toml(cfg))
        return 0

    from jamesd.compose import RunOptions, run

    opts = RunOptions(virtual=args.virtual, emulator_firmware=args.firmware, emulator_faults=args.emulator_faults,
                      duration_s=args.duration,
                      record_dir=Path(args.record) if args.record else None, record_required=args.record_required,
                      status_out=None if cfg.loop.status_interval_s <= 0 else sys.stdout,
                      argv=tuple(["jamesd", *argv]))
    return run(cfg, opts)


if __name__ == "__main__":
    sys.exit(main())
