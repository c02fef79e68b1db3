"""jamesd-target X Y Z [--repeat HZ]: send a target position (m, base frame) to jamesd over Zenoh.

One shot by default: waits until the daemon's target subscriber is matched (``--wait`` seconds), publishes the
target once and waits (``--wait`` seconds again) for the daemon's state to echo it (its ``seq``). Exit 0 when the
daemon follows it (active, not held); 1 with the reason otherwise (no daemon, the target not taken, held, a fault,
not reachable); 2 for a bad command line or target. With ``--repeat HZ`` it republishes at that rate until Ctrl-C,
``--count`` messages or ``--duration`` seconds, and exits 0 when the daemon followed the last one.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from typing import Any

from jamesd_client.client import (
    ArmClient,
    add_connection_arguments,
    connection_endpoints,
    is_this_target,
    not_following,
)
from jamesd_client.messages import MessageError, encode_target

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2

_DESCRIPTION = ("Send a target position (metres, the arm's base frame) to jamesd over Zenoh and check that the "
                "daemon follows it (its state echoes the target).")
_EPILOG = ("Exit status: 0 the daemon follows the target, 1 it does not (no daemon, not taken, held, a fault, not "
           "reachable: the reason is printed), 2 usage error. Example: jamesd-target 0.20 -0.20 -0.10")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd-target``."""
    ap = argparse.ArgumentParser(prog="jamesd-target", description=_DESCRIPTION, epilog=_EPILOG)
    # three positionals, not nargs=3 with a tuple metavar: that crashes --help on Python 3.11's argparse
    ap.add_argument("x", type=float, help="target x, metres (arm base frame)")
    ap.add_argument("y", type=float, help="target y, metres")
    ap.add_argument("z", type=float, help="target z, metres")
    ap.add_argument("--repeat", type=float, metavar="HZ", default=0.0, help="republish at HZ until stopped")
    ap.add_argument("--count", type=int, default=0, help="with --repeat: stop after N messages")
    ap.add_argument("--duration", type=float, default=0.0, help="with --repeat: stop after S seconds")
    add_connection_arguments(ap)
    ap.add_argument("--wait", type=float, default=3.0, metavar="S",
                    help="seconds to wait for the daemon, and again for its state to echo the target (default 3)")
    return ap


def verdict(st: dict[str, Any] | None) -> str | None:
    """Why a state that echoes the target does not mean "followed" (None: it does)."""
    if st is None:
        return "the daemon's state never echoed the target (not taken: rejected, or replaced by another target)"
    if (why := not_following(st)) is not None:
        return why
    if st.get("reachable") is False:
        return "the daemon took the target but it is not reachable inside the joint limits"
    return None


def _echo(arm: ArmClient, p: list[float], seq: int, timeout: float) -> dict[str, Any] | None:
    """The first state echoing target ``seq`` within ``timeout`` s (None if none)."""
    for st in arm.states(timeout):
        if is_this_target(st, p, seq):
            return st
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = build_parser().parse_args(argv)
    p = [args.x, args.y, args.z]
    try:
        encode_target(p)
    except MessageError as exc:
        print(f"jamesd-target: invalid target: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.repeat < 0 or (args.repeat and not math.isfinite(args.repeat)):
        print("jamesd-target: --repeat must be a positive rate in Hz", file=sys.stderr)
        return EXIT_USAGE
    if not args.wait > 0:
        print("jamesd-target: --wait must be > 0 seconds", file=sys.stderr)
        return EXIT_USAGE
    connect = connection_endpoints(args)
    where = ", ".join(connect) or args.zenoh_config
    try:
        arm = ArmClient(connect, args.prefix, config_file=args.zenoh_config)
    except Exception as exc:  # zenoh.ZError, OSError, ValueError: a bad endpoint or configuration file
        print(f"jamesd-target: cannot open a Zenoh session to {where}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with arm:
        if not arm.wait_connected(args.wait):
            if arm.latest_state(0.5) is not None:  # it runs, but this session may not see its target subscriber
                print(f"jamesd-target: jamesd's state arrives via {where}, but its target subscriber is not visible "
                      "to this session: it may not send targets (with the secure profile only 'vision' may, "
                      "docs/security.md)", file=sys.stderr)
            else:
                print(f"jamesd-target: no jamesd subscriber on {args.prefix}/target via {where} within "
                      f"{args.wait:g} s (is it running? --connect ENDPOINT for another host or a router)",
                      file=sys.stderr)
            return EXIT_FAILED
        if not args.repeat:
            seq = arm.send_target(p)
            st = _echo(arm, p, seq, args.wait)
            why = verdict(st)
            if why is not None:
                print(f"jamesd-target: target {p} m (seq {seq}): {why}", file=sys.stderr)
                return EXIT_FAILED
            assert st is not None
            err = st.get("err")
            print(f"target {p} m (seq {seq}) followed by jamesd"
                  + ("" if err is None else f"; the hand is {err * 1000:.1f} mm from it"))
            return EXIT_OK
        return _repeat(arm, args, p)


def _repeat(arm: ArmClient, args: argparse.Namespace, p: list[float]) -> int:
    stop = False

    def _stop(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    period = 1.0 / args.repeat
    t0 = time.monotonic()
    n = 0
    seq = 0
    followed: set[int] = set()
    while not stop:
        seq = arm.send_target(p)
        n += 1
        if (args.count and n >= args.count) or (args.duration and time.monotonic() - t0 >= args.duration):
            break
        while (st := arm.poll_state()) is not None:
            if st.get("target_seq") is not None and verdict(st) is None:
                followed.add(st["target_seq"])
        time.sleep(max(0.0, t0 + n * period - time.monotonic()))
    last = _echo(arm, p, seq, args.wait)
    why = verdict(last)
    if why is None:
        followed.add(seq)
    print(f"sent {n} targets at {args.repeat:g} Hz; {len(followed)} followed by jamesd")
    if why is not None:
        print(f"jamesd-target: the last target (seq {seq}): {why}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
