"""``jamesd-target X Y Z [--repeat HZ]``: publish a target position (m, base frame) to jamesd over Zenoh.

One-shot by default: waits until the daemon's target subscriber is matched (``--wait`` seconds), publishes once
and exits 0; exits 1 when no daemon is reachable. With ``--repeat HZ`` it republishes at that rate until Ctrl-C,
``--count`` messages or ``--duration`` seconds.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time

from jamesd.client import DEFAULT_CONNECT, ArmClient
from jamesd.messages import MessageError, encode_target


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd-target``."""
    ap = argparse.ArgumentParser(prog="jamesd-target", description=__doc__.split("\n\n")[0])
    # three positionals, not nargs=3 with a tuple metavar: that crashes --help on Python 3.11's argparse
    ap.add_argument("x", type=float, help="target x, metres (arm base frame)")
    ap.add_argument("y", type=float, help="target y, metres")
    ap.add_argument("z", type=float, help="target z, metres")
    ap.add_argument("--repeat", type=float, metavar="HZ", default=0.0, help="republish at HZ until stopped")
    ap.add_argument("--count", type=int, default=0, help="with --repeat: stop after N messages")
    ap.add_argument("--duration", type=float, default=0.0, help="with --repeat: stop after S seconds")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help=f"Zenoh endpoint of the daemon or a router (default {DEFAULT_CONNECT[0]}); repeatable")
    ap.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    ap.add_argument("--prefix", default="james/arm", help="key prefix (default james/arm)")
    ap.add_argument("--wait", type=float, default=3.0, help="seconds to wait for the daemon (default 3)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        encode_target([args.x, args.y, args.z])
    except MessageError as exc:
        print(f"jamesd-target: invalid target: {exc}", file=sys.stderr)
        return 2
    if args.repeat < 0 or (args.repeat and not math.isfinite(args.repeat)):
        print("jamesd-target: --repeat must be a positive rate in Hz", file=sys.stderr)
        return 2
    connect = tuple(args.connect) if args.connect else (() if args.zenoh_config else DEFAULT_CONNECT)
    with ArmClient(connect, args.prefix, config_file=args.zenoh_config) as arm:
        if not arm.wait_connected(args.wait):
            print(f"jamesd-target: no jamesd subscriber on {args.prefix}/target via {', '.join(connect) or 'config'}"
                  f" within {args.wait:g} s", file=sys.stderr)
            return 1
        if not args.repeat:
            seq = arm.send_target([args.x, args.y, args.z])
            print(f"sent target {[args.x, args.y, args.z]} m (seq {seq})")
            return 0
        stop = False

        def _stop(*_: object) -> None:
            nonlocal stop
            stop = True

        signal.signal(signal.SIGINT, _stop)
        signal.signal(signal.SIGTERM, _stop)
        period = 1.0 / args.repeat
        t0 = time.monotonic()
        n = 0
        while not stop:
            arm.send_target([args.x, args.y, args.z])
            n += 1
            if (args.count and n >= args.count) or (args.duration and time.monotonic() - t0 >= args.duration):
                break
            next_t = t0 + n * period
            time.sleep(max(0.0, next_t - time.monotonic()))
        print(f"sent {n} targets at {args.repeat:g} Hz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
