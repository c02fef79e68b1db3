"""A small Python API for processes that talk to jamesd over Zenoh (a vision process, a monitor, a test).

Example::

    from jamesd_client import ArmClient, UnreachableTarget

    with ArmClient(connect=("tcp/127.0.0.1:7447",)) as arm:   # the daemon's default endpoint
        if not arm.wait_connected(5.0):
            raise SystemExit("no jamesd on tcp/127.0.0.1:7447 (is it running? another host: its address)")
        try:
            st = arm.reach((0.25, 0.10, -0.20), tol_m=0.01, timeout_s=10.0)   # metres, the model's base frame
            print(f"reached: hand {st['x']} m, {st['err'] * 1000:.1f} mm from the target")
        except UnreachableTarget as exc:
            print(f"the arm cannot get there: {exc}")
        except TimeoutError as exc:
            print(f"not there in time: {exc}")

Targets are validated with the daemon's own rules (:func:`jamesd_client.messages.encode_target`) before they
leave, so a bad target is a ``MessageError`` here rather than a silent rejection there.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import zenoh

from jamesd_client.messages import MessageError, decode_state, encode_command, encode_target

DEFAULT_CONNECT: tuple[str, ...] = ("tcp/127.0.0.1:7447",)


def not_following(st: dict[str, Any]) -> str | None:
    """Why the daemon whose state message this is follows no target: a fault, a mode other than active, an
    operator hold; None when it follows (ArmClient.reach and jamesd-target say it in these words)."""
    if st.get("faults"):
        return f"the daemon is in {st['mode']}: {'; '.join(st['faults'])}"
    if st.get("mode") != "active":
        return f"the daemon is {st.get('mode')}, not active"
    if st.get("held"):
        return "the daemon is held (jamesd-ctl resume)"
    return None


def add_connection_arguments(ap: argparse.ArgumentParser) -> None:
    """The command-line tools' ``--connect``, ``--zenoh-config`` and ``--prefix``."""
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help=f"Zenoh endpoint of the daemon or a router (default {DEFAULT_CONNECT[0]}); repeatable")
    ap.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file (routers, TLS)")
    ap.add_argument("--prefix", default="james/arm", help="the daemon's key prefix (default james/arm)")


def connection_endpoints(args: argparse.Namespace) -> tuple[str, ...]:
    """The endpoints those arguments name: ``--connect``, else none with ``--zenoh-config`` (the file says), else
    the default."""
    return tuple(args.connect) if args.connect else (() if args.zenoh_config else DEFAULT_CONNECT)


def client_config(connect: Sequence[str] = DEFAULT_CONNECT, listen: Sequence[str] = (), mode: str = "peer",
                  config_file: str | None = None, multicast_scouting: bool = False) -> zenoh.Config:
    """A zenoh.Config for a client process: connect to the daemon's endpoint, no multicast scouting.

    Without a file and without ``listen`` the process listens nowhere (Zenoh's peer default would listen on every
    interface on a random port): it only dials out to ``connect``.
    """
    if config_file:
        cfg = zenoh.Config.from_file(config_file)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen and config_file:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return cfg


class UnreachableTarget(RuntimeError):  # noqa: N818 (the name the issue and the docs use)
    """The daemon says the target cannot be reached: no posture inside the joint limits puts the hand within 2 mm
    of it (its state echoes the target with ``reachable`` false). ``state`` is that state message."""

    def __init__(self, p: Sequence[float], seq: int, state: dict[str, Any]) -> None:
        err = state.get("err")
        super().__init__(f"target {tuple(float(v) for v in p)} m (seq {seq}) is not reachable inside the joint "
                         f"limits (the hand stays {'?' if err is None else f'{err * 1000:.0f}'} mm from it)")
        self.p = tuple(float(v) for v in p)
        self.seq = seq
        self.state = state


def is_this_target(st: dict[str, Any], p: Sequence[float], seq: int) -> bool:
    """The state echoes this target: the same ``seq``, and the same position (another client may use the seq too)."""
    t = st.get("target")
    return st.get("target_seq") == seq and t is not None and all(
        math.isclose(a, float(b), abs_tol=1e-9) for a, b in zip(t, p, strict=True))


class ArmClient:
    """Publish targets and commands to jamesd and read its state stream.

    Args:
        connect: Zenoh endpoints to connect to (the daemon's listen endpoint, or a router).
        prefix: the daemon's key prefix (``james/arm``).
        listen: endpoints this client listens on (rarely needed).
        mode: ``peer`` or ``client``.
        config_file: a Zenoh JSON5 file used as the base configuration.
        state_queue: how many state messages :meth:`states` buffers (older ones are dropped).
    """

    def __init__(self, connect: Sequence[str] = DEFAULT_CONNECT, prefix: str = "james/arm", *,
                 listen: Sequence[str] = (), mode: str = "peer", config_file: str | None = None,
                 state_queue: int = 4096) -> None:
        self.prefix = prefix
        self.session = zenoh.open(client_config(connect, listen, mode, config_file))
        self._target_pub = self.session.declare_publisher(f"{prefix}/target")
        self._cmd_pub = self.session.declare_publisher(f"{prefix}/command")
        self._state_sub = self.session.declare_subscriber(f"{prefix}/state", zenoh.handlers.RingChannel(state_queue))
        self._seq = 0
        self.bad_states = 0

    # -- sending ------------------------------------------------------------------------------------------------
    def wait_connected(self, timeout: float = 5.0) -> bool:
        """Wait until the daemon's target subscriber is matched (so the next target is not lost); True if so."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self._target_pub.matching_status.matching:
                return True
            time.sleep(0.005)
        return False

    def is_connected(self) -> bool:
        """True while the daemon's target subscriber is matched (now, without waiting)."""
        return bool(self._target_pub.matching_status.matching)

    def send_target(self, p: Sequence[float], stamp: float | None = None, seq: int | None = None) -> int:
        """Publish a target ``p`` (m, base frame). ``seq`` defaults to an increasing counter; returns it."""
        if seq is None:
            self._seq += 1
            seq = self._seq
        self._target_pub.put(encode_target(p, time.time() if stamp is None else stamp, seq))
        return seq

    def reach(self, p: Sequence[float], tol_m: float = 0.01, timeout_s: float = 10.0) -> dict[str, Any]:
        """Send the target ``p`` (m, base frame) and wait until the hand is within ``tol_m`` (m) of it.

        Returns the first state message in which the daemon follows *this* target (echoed by its ``seq``) with the
        hand within ``tol_m`` (``err``). States from before the target was taken, or about another one, are skipped.

        Raises:
            UnreachableTarget: a state following this target says ``reachable`` false (no posture inside the joint
                limits gets the hand within 2 mm).
            TimeoutError: not within ``tol_m`` after ``timeout_s`` s; the message says why when it can (no daemon,
                the target never taken, held, a fault, the last distance).
            MessageError: ``p`` is not a valid target (3 finite numbers within 5 m).
        """
        end = time.monotonic() + timeout_s
        if not self.is_connected() and not self.wait_connected(max(0.0, min(timeout_s, 5.0))):
            raise TimeoutError(f"no jamesd subscribed to {self.prefix}/target (is it running and reachable?)")
        seq = self.send_target(p)
        last: dict[str, Any] | None = None  # the newest state of any kind
        ours: dict[str, Any] | None = None  # the newest state following this target
        for st in self.states(max(0.0, end - time.monotonic())):
            last = st
            if not is_this_target(st, p, seq):
                continue
            ours = st
            if st.get("reachable") is False:
                raise UnreachableTarget(p, seq, st)
            err = st.get("err")
            if err is not None and err <= tol_m:
                return st
        raise TimeoutError(f"target {tuple(float(v) for v in p)} m (seq {seq}) not reached within {tol_m * 1000:g} mm "
                           f"in {timeout_s:g} s: {self._why(last, ours)}")

    @staticmethod
    def _why(last: dict[str, Any] | None, ours: dict[str, Any] | None) -> str:
        if last is None:
            return "no state message from the daemon"
        if (why := not_following(last)) is not None:
            return why
        if ours is None:
            return "the daemon never took the target (another target replaced it, or it was rejected)"
        err = ours.get("err")
        return "no hand position" if err is None else f"the hand is still {err * 1000:.1f} mm from it"

    def send_raw_target(self, payload: bytes) -> None:
        """Publish arbitrary bytes on the target key (for tests of the daemon's validation)."""
        self._target_pub.put(payload)

    def command(self, cmd: str) -> None:
        """Send an operator command: ``hold``, ``resume`` or ``stop``."""
        self._cmd_pub.put(encode_command(cmd))

    def hold(self) -> None:
        """Ask the daemon to hold the current position (targets are ignored until resume)."""
        self.command("hold")

    def resume(self) -> None:
        """Ask the daemon to follow targets again after a hold."""
        self.command("resume")

    def stop(self) -> None:
        """Ask the daemon to stop the arm and shut down cleanly."""
        self.command("stop")

    # -- receiving ----------------------------------------------------------------------------------------------
    def poll_state(self) -> dict[str, Any] | None:
        """The oldest buffered state message, or None when none is waiting (malformed ones are counted)."""
        while True:
            sample = self._state_sub.try_recv()
            if sample is None:
                return None
            try:
                return decode_state(sample.payload.to_bytes())
            except MessageError:
                self.bad_states += 1

    def states(self, timeout: float) -> Iterator[dict[str, Any]]:
        """Yield state messages as they arrive, for at most ``timeout`` seconds."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            st = self.poll_state()
            if st is None:
                time.sleep(0.002)
                continue
            yield st

    def latest_state(self, timeout: float = 1.0) -> dict[str, Any] | None:
        """Drain the buffer and return the newest state (waiting up to ``timeout`` s for one)."""
        end = time.monotonic() + timeout
        last = None
        while True:
            st = self.poll_state()
            if st is not None:
                last = st
                continue
            if last is not None or time.monotonic() >= end:
                return last
            time.sleep(0.002)

    def wait_state(self, predicate: Callable[[dict[str, Any]], bool], timeout: float) -> dict[str, Any] | None:
        """The first state message satisfying ``predicate`` within ``timeout`` s, else None."""
        for st in self.states(timeout):
            if predicate(st):
                return st
        return None

    def close(self) -> None:
        """Close the Zenoh session."""
        self.session.close()

    def __enter__(self) -> ArmClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
