"""``jamesd-view``: the arm live in Foxglove — a Zenoh monitor of the state stream serving the Foxglove WebSocket
protocol (and, with ``--mcap FILE``, writing the same channels to an MCAP file).

    jamesd --virtual &                     # or the daemon on the robot
    jamesd-view                            # then open ws://127.0.0.1:8765 in Foxglove (docs/foxglove.md)
    jamesd-view --connect tcp/192.168.1.10:7447 --config /etc/jamesd/config.toml --mcap run.mcap

It is a separate process and a plain Zenoh subscriber (peer or client mode, multicast scouting off, listening on no
port unless a Zenoh file says so): it never publishes to the daemon, and a slow viewer drops state messages from its
own ring buffer instead of slowing the daemon. The WebSocket server binds 127.0.0.1 unless ``--host`` opens it, and
advertises no client-publish capability (a Foxglove user cannot send to the robot through it). Channels and their
clock: :mod:`jamesd.view.channels`; log times are this process's wall clock when a state arrives.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path
from types import FrameType

from jamesd.config import ConfigError, load
from jamesd.messages import MessageError, decode_state
from jamesd_client.client import DEFAULT_CONNECT, client_config

DEFAULT_PORT = 8765
STATE_QUEUE = 256  # state messages buffered between Zenoh and the publisher (the oldest dropped when full)
POLL_S = 0.002
SILENCE_S = 3.0  # no state for this long: say so (stderr and /jamesd/log), once per silence

log = logging.getLogger("jamesd.view")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd-view``."""
    ap = argparse.ArgumentParser(prog="jamesd-view", description="Serve jamesd's state stream to Foxglove "
                                 "(WebSocket protocol; 3D arm, plots, log) and optionally record it as MCAP.",
                                 epilog="Open Foxglove, 'Open connection', Foxglove WebSocket, ws://HOST:PORT; "
                                        "layout: docs/foxglove-layout.json. Exit status 0 on Ctrl-C/SIGTERM, "
                                        "1 cannot serve or open Zenoh, 2 usage or configuration error, 3 the view "
                                        "extra is not installed.")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help=f"Zenoh endpoint of the daemon or a router (repeatable; default {DEFAULT_CONNECT[0]})")
    ap.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file (routers, TLS, ACL)")
    ap.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh session mode (default peer)")
    ap.add_argument("--prefix", metavar="P", help="the daemon's key prefix (default: zenoh.prefix of --config, "
                    "james/arm)")
    ap.add_argument("--config", metavar="FILE", help="the daemon's TOML configuration: joints, robot.urdf, limits "
                    "(default: James's)")
    ap.add_argument("--host", default="127.0.0.1", help="address the Foxglove server binds (default 127.0.0.1; "
                    "0.0.0.0 opens it to the network)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"Foxglove WebSocket port (default "
                    f"{DEFAULT_PORT}; 0 = any free port, printed at start)")
    ap.add_argument("--mcap", metavar="FILE", help="also write the channels to this MCAP file (replaced)")
    ap.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    ap.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return ap


class _Stop:
    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``jamesd-view``; returns the exit status."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if not 0 <= args.port <= 65535:
        ap.error("--port must be 0..65535")
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        from jamesd.view import require_foxglove

        require_foxglove()
    except ImportError as exc:
        print(f"jamesd-view: {exc}", file=sys.stderr)
        return 3
    try:
        cfg = load(args.config)
    except (ConfigError, OSError) as exc:
        print(f"jamesd-view: configuration error: {exc}", file=sys.stderr)
        return 2
    import foxglove
    import zenoh
    from foxglove.messages import LogLevel

    from jamesd.view.channels import ArmView

    prefix = args.prefix or cfg.zenoh.prefix
    connect = tuple(args.connect) if args.connect else (() if args.zenoh_config else DEFAULT_CONNECT)
    stop = _Stop()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}

    ctx = foxglove.Context()
    writer = foxglove.open_mcap(args.mcap, allow_overwrite=True, context=ctx) if args.mcap else None
    server = None
    session = None
    try:
        view = ArmView(ctx, cfg, config_dir=Path(args.config).parent if args.config else None)
        try:
            server = foxglove.start_server(name=f"jamesd {prefix}", host=args.host, port=args.port,
                                           capabilities=[], context=ctx)
        except Exception as exc:  # the SDK raises its own error types (address in use, bad host)
            print(f"jamesd-view: cannot serve Foxglove on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 1
        try:
            session = zenoh.open(client_config(connect, (), args.mode, args.zenoh_config))
        except Exception as exc:  # zenoh.ZError and file errors of --zenoh-config
            print(f"jamesd-view: cannot open the Zenoh session: {exc}", file=sys.stderr)
            return 1
        sub = session.declare_subscriber(f"{prefix}/state", zenoh.handlers.RingChannel(STATE_QUEUE))
        print(f"jamesd-view: Foxglove WebSocket on ws://{args.host}:{server.port}, state from Zenoh "
              f"{', '.join(connect) or args.zenoh_config} key {prefix}/state"
              + (f", writing {args.mcap}" if args.mcap else ""), flush=True)
        view.note(LogLevel.Info, f"jamesd-view started: {prefix}/state via {', '.join(connect) or args.zenoh_config}",
                  time.time_ns())
        end = None if args.duration is None else time.monotonic() + args.duration
        bad = 0
        last = time.monotonic()  # the newest state's arrival (or the start)
        silent = False
        source = ", ".join(connect) or args.zenoh_config
        while not stop.requested and (end is None or time.monotonic() < end):
            sample = sub.try_recv()
            if sample is None:
                if not silent and time.monotonic() - last > SILENCE_S:
                    silent = True
                    text = (f"no state on {prefix}/state for {SILENCE_S:g} s: is jamesd running and reachable at "
                            f"{source}?")
                    log.warning("%s", text)
                    view.note(LogLevel.Warning, text, time.time_ns())
                time.sleep(POLL_S)
                continue
            last = time.monotonic()
            if silent:
                silent = False
                log.info("state messages arriving on %s/state", prefix)
                view.note(LogLevel.Info, f"state messages arriving on {prefix}/state", time.time_ns())
            try:
                msg = decode_state(sample.payload.to_bytes())
            except MessageError as exc:
                bad += 1
                if bad == 1 or bad % 1000 == 0:
                    log.warning("malformed state message #%d: %s", bad, exc)
                continue
            view.state(msg, time.time_ns())
        log.info("stopping: %d states shown, %d malformed, %d not drawn", view.states, bad, view.scene_skipped)
    finally:
        if session is not None:
            session.close()
        if server is not None:
            server.stop()
        if writer is not None:
            writer.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(main())
