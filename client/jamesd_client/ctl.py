"""jamesd-ctl hold|resume|stop|status: operate a running jamesd over Zenoh, and check that it obeyed.

    jamesd-ctl status                    # mode, held, target, error, faults of the daemon on tcp/127.0.0.1:7447
    jamesd-ctl status --json             # the newest state message as JSON
    jamesd-ctl hold                      # freeze the arm where it is (targets ignored until resume)
    jamesd-ctl resume                    # follow targets again
    jamesd-ctl stop                      # stop the arm, idle and disable the boards, exit the daemon (like SIGTERM)
    jamesd-ctl --connect tcp/192.168.1.10:7447 status      # through a router or on another host

Each command waits for the daemon's state stream and checks the result in it: ``held`` true after ``hold``,
false after ``resume``, the daemon gone (no more states, its subscribers undeclared) after ``stop``.
Exit status: 0 done, 1 no daemon answering (or it did not obey within ``--timeout``), 2 usage error.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import zenoh

from jamesd_client.client import ArmClient, add_connection_arguments, connection_endpoints

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
COMMANDS = ("hold", "resume", "stop", "status")


_DESCRIPTION = "Operate a running jamesd over Zenoh (hold, resume, stop, status), and check that it obeyed."


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd-ctl``."""
    ap = argparse.ArgumentParser(prog="jamesd-ctl", description=_DESCRIPTION,
                                 epilog="Exit status: 0 done, 1 no daemon or not obeyed, 2 usage error.")
    ap.add_argument("command", choices=COMMANDS, help="hold, resume, stop or status")
    ap.add_argument("--json", action="store_true", help="status: print the newest state message as JSON")
    add_connection_arguments(ap)
    ap.add_argument("--timeout", type=float, default=3.0, metavar="S",
                    help="seconds to wait for the daemon and for the result (default 3; stop: twice that)")
    return ap


def _fmt_vec(v: Any, unit: str) -> str:
    return "none" if v is None else "(" + ", ".join(f"{x:+.3f}" for x in v) + f") {unit}"


def status_text(st: dict[str, Any]) -> str:
    """The human form of a state message: mode, held, target, error, faults (then hand and counters)."""
    err = st.get("err")
    seq = st.get("target_seq")
    faults = st.get("faults") or []
    rows = [
        ("mode", str(st["mode"])),
        ("held", "yes" if st.get("held") else "no"),
        ("target", _fmt_vec(st.get("target"), "m") + ("" if seq is None else f" (seq {seq})")),
        ("error", "none" if err is None else f"{err * 1000:.1f} mm"),
        ("faults", "none" if not faults else "; ".join(str(f) for f in faults)),
        *([("result", str(st["result"]))] if st.get("result") is not None else []),
        ("hand", _fmt_vec(st.get("x"), "m")),
        ("q", "(" + ", ".join(f"{x:.2f}" for x in st["q"]) + ") deg"),
        ("t", f"{st['t']:.1f} s, {st.get('overruns', 0)} overruns, {st.get('rejected', 0)} targets rejected"
              + _reasons(st.get("rejected_by"))),
        *([("record", _recording(st))] if st.get("recording") is not None else []),
    ]
    return "\n".join(f"{k + ':':<8} {v}" for k, v in rows)


def _reasons(by: dict[str, int] | None) -> str:
    """`` (not_msgpack 12, non_finite 3)``: the rejections per reason, most frequent first ('' when none)."""
    if not by:
        return ""
    return " (" + ", ".join(f"{k} {v}" for k, v in sorted(by.items(), key=lambda kv: (-kv[1], kv[0]))) + ")"


def _recording(st: dict[str, Any]) -> str:
    dropped = st.get("recording_dropped") or 0
    return ("recording" if st["recording"] else "STOPPED (see the daemon's log and run.json)") + (
        f", {dropped} ticks/frames dropped" if dropped else "")


def _wait(arm: ArmClient, done: Callable[[dict[str, Any]], bool], timeout: float,
          resend: Callable[[], None] | None = None) -> dict[str, Any] | None:
    """The first state satisfying ``done`` within ``timeout`` s; ``resend`` again every 0.5 s meanwhile."""
    end = time.monotonic() + timeout
    next_send = time.monotonic() + 0.5
    while time.monotonic() < end:
        st = arm.latest_state(min(0.1, max(0.0, end - time.monotonic())))
        if st is not None and done(st):
            return st
        if resend is not None and time.monotonic() >= next_send:
            resend()
            next_send += 0.5
    return None


def _gone(arm: ArmClient, timeout: float) -> bool:
    """True once the daemon has undeclared its subscribers and published no state for 0.3 s, within ``timeout``."""
    end = time.monotonic() + timeout
    last_state = time.monotonic()
    while time.monotonic() < end:
        if arm.poll_state() is not None:
            last_state = time.monotonic()
            continue
        if not arm.is_connected() and time.monotonic() - last_state > 0.3:
            return True
        time.sleep(0.01)
    return False


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``jamesd-ctl``; returns the exit status."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.timeout > 0:
        ap.error("--timeout must be > 0 seconds")
    if args.json and args.command != "status":
        ap.error("--json goes with status")
    connect = connection_endpoints(args)
    where = ", ".join(connect) or args.zenoh_config
    try:
        arm = ArmClient(connect, args.prefix, config_file=args.zenoh_config)
    except (zenoh.ZError, OSError, ValueError) as exc:  # a bad endpoint or configuration file
        print(f"jamesd-ctl: cannot open a Zenoh session to {where}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    with arm:
        st = arm.latest_state(args.timeout)
        if st is None:
            print(f"jamesd-ctl: no jamesd on {args.prefix}/state via {where} within {args.timeout:g} s "
                  "(is it running? --connect ENDPOINT for another host or a router)", file=sys.stderr)
            return EXIT_FAILED
        if args.command == "status":  # reading the state needs no more (a secure profile's monitor may only read)
            print(json.dumps(st, sort_keys=True) if args.json else status_text(st))
            return EXIT_OK
        if not arm.wait_connected(max(0.1, args.timeout / 2)):
            print(f"jamesd-ctl: {args.command}: jamesd's state arrives via {where}, but its command subscriber is not "
                  "visible to this session: it may not send commands (with the secure profile only 'vision' may, "
                  "docs/security.md)", file=sys.stderr)
            return EXIT_FAILED
        if args.command == "stop":
            arm.stop()
            if _gone(arm, 2 * args.timeout):
                print("jamesd-ctl: stop: the daemon stopped the arm and exited")
                return EXIT_OK
            print(f"jamesd-ctl: stop: the daemon is still there after {2 * args.timeout:g} s", file=sys.stderr)
            return EXIT_FAILED
        want = args.command == "hold"
        if st["mode"] != "active":
            print(f"jamesd-ctl: {args.command}: the daemon is {st['mode']}, not active", file=sys.stderr)
            return EXIT_FAILED
        send = arm.hold if want else arm.resume
        send()
        got = _wait(arm, lambda s: bool(s.get("held")) is want, args.timeout, resend=send)
        if got is None:
            print(f"jamesd-ctl: {args.command}: not obeyed: held is not {str(want).lower()} after "
                  f"{args.timeout:g} s", file=sys.stderr)
            return EXIT_FAILED
        print(f"jamesd-ctl: {args.command}: held = {str(want).lower()}")
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
