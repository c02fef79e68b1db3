"""The daemon's Zenoh I/O: session from :class:`~jamesd.config.ZenohConfig`, target and command subscribers,
state publisher (the contract is in docs/zenoh.md; the schemas in :mod:`jamesd.messages`).

The target and command subscribers validate every sample in Zenoh's callback thread, as it arrives
(:meth:`jamesd.io.link.TargetInbox.offer`: a few µs, the payload's size checked before it is copied), so only valid
targets and commands are kept for the loop, which takes them once per tick; garbage at any rate is counted per
reason and never hides a valid target. The control loop itself never waits for Zenoh — except for the GIL, which a
callback holds for those few µs: with the loop on SCHED_FIFO, :meth:`ZenohIO.set_realtime` puts every Zenoh thread
that runs a callback on SCHED_FIFO too (the lowest priority), so that no ordinary process can preempt a callback
while the loop waits for the GIL (measured under a 10 kHz garbage flood on the loaded 2-core VM: 93 and 8 loop
overruns, lateness p99.9 22.7 and 10.0 ms without it; 0 and 0, 1.5 ms with it; benchmarks/target_flood.py).
It puts Zenoh's runtime threads (:data:`ZENOH_RUNTIME_THREAD`: they read and write the sockets and wake the callback
thread; a target passes 3–4 of them) on that priority as well: on SCHED_OTHER each wake-up waits behind whatever
else runs on a loaded host, and those waits were the put → callback hop's tail (benchmarks/latency.py, BENCHMARKS.md).
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import threading

import zenoh

from jamesd.config import ZenohConfig
from jamesd.io.link import CommandInbox, TargetInbox
from jamesd.loop import process_threads, set_thread_fifo
from jamesd.messages import MAX_PAYLOAD_BYTES, R_TOO_LARGE, MessageError

log = logging.getLogger(__name__)


class ZenohSetupError(RuntimeError):
    """The Zenoh session could not be configured or opened (bad endpoint, config file, port in use)."""


def make_config(zc: ZenohConfig) -> zenoh.Config:
    """A zenoh.Config from ours: the JSON5 file (if any) as the base, then mode, scouting and endpoints.

    Without a file: ``mode``, ``scouting/multicast/enabled`` and ``listen``/``connect`` are set from ``zc``
    (an empty ``listen`` means listening nowhere, not Zenoh's every-interface default).
    With a file: the file decides mode and scouting; ``zc.listen``/``zc.connect`` are appended to its endpoints.
    """
    try:
        if zc.config_file:
            cfg = zenoh.Config.from_file(zc.config_file)
        else:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", json.dumps(zc.mode))
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
        for key, eps in (("listen/endpoints", zc.listen), ("connect/endpoints", zc.connect)):
            if not eps and zc.config_file:
                continue  # the file's own endpoints stand (without a file: empty means none, not Zenoh's default)
            base = _endpoint_list(cfg, key) if zc.config_file else []
            cfg.insert_json5(key, json.dumps(base + [e for e in eps if e not in base]))
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise ZenohSetupError(f"invalid Zenoh configuration: {exc}") from None
    return cfg


def _endpoint_list(cfg: zenoh.Config, key: str) -> list[str]:
    try:
        cur = json.loads(cfg.get_json(key))
    except (zenoh.ZError, ValueError):
        return []
    if isinstance(cur, dict):  # per-mode endpoints {"peer": [...], "router": [...]}
        return []
    return list(cur) if isinstance(cur, list) else []


_RUST_SOURCE = re.compile(r"\s+at \S+\.rs:\d+\.?")  # " at /root/.cargo/.../unicast.rs:338." in Zenoh's errors
_IN_USE = re.compile(r"bound to ([a-z0-9]+/\S+?):?\s*\[")  # "listener bound to tcp/127.0.0.1:7447: [..."


def open_session(zc: ZenohConfig) -> zenoh.Session:
    """Open a Zenoh session; raise :class:`ZenohSetupError` naming the endpoints if it fails (an endpoint already
    in use: which one, and the option that changes it)."""
    cfg = make_config(zc)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        text = _RUST_SOURCE.sub("", str(exc)).strip()
        if "Address already in use" in text or "os error 98" in text:
            m = _IN_USE.search(text)
            where = m.group(1) if m else ", ".join(zc.listen) or "an endpoint of the Zenoh configuration file"
            raise ZenohSetupError(
                f"the Zenoh endpoint {where} is already in use (another jamesd, or another program, listens on "
                "it): stop that one, or listen elsewhere with --zenoh-listen ENDPOINT (e.g. tcp/127.0.0.1:7448; "
                "[zenoh] listen in --config, or the listen endpoints of --zenoh-config FILE); clients then "
                "connect there (--connect ENDPOINT)") from None
        raise ZenohSetupError(f"cannot open Zenoh session (listen={list(zc.listen)}, connect={list(zc.connect)}, "
                              f"config_file={zc.config_file or None}): {text}") from None


ZENOH_RUNTIME_THREAD = re.compile(r"(?:app|acc|net|rx|tx)-\d+")
"""The names Zenoh gives its runtime threads (zenoh-runtime's pools: application, acceptor, net, rx, tx), one
process-wide set shared by every session; a thread Zenoh starts later inherits the policy of the one starting it."""


class _CallbackThreads:
    """Puts each thread that runs a subscriber callback on SCHED_FIFO ``priority`` (at its first callback), and
    Zenoh's runtime threads (:data:`ZENOH_RUNTIME_THREAD`) when the priority is set and at each new callback thread."""

    def __init__(self) -> None:
        self.priority: int | None = None  # None: leave the threads as Zenoh made them
        self.elevated: set[int] = set()  # thread ids done (or refused)
        self.refused = 0

    def enter(self) -> None:
        """Called first in every callback: ≈0.1 µs once the thread is done."""
        if self.priority is None:
            return
        ident = threading.get_native_id()
        if ident in self.elevated:
            return
        self.elevated.add(ident)
        if not set_thread_fifo(ident, self.priority):  # not permitted: the callbacks keep working, less shielded
            self.refused += 1
        self.elevate_runtime()

    def elevate_runtime(self) -> None:
        """Zenoh's runtime threads not yet done, on SCHED_FIFO ``priority`` (refusals counted)."""
        if self.priority is None:
            return
        for tid, name in process_threads().items():
            if tid not in self.elevated and ZENOH_RUNTIME_THREAD.fullmatch(name):
                self.elevated.add(tid)
                if not set_thread_fifo(tid, self.priority):
                    self.refused += 1


def _too_large(n: int) -> MessageError:
    return MessageError(R_TOO_LARGE, f"{n} bytes > {MAX_PAYLOAD_BYTES}")


class _Subscription:
    """Zenoh's side of an inbox (mixed in before :class:`TargetInbox` or :class:`CommandInbox`): every sample is
    size-checked and offered to the inbox in Zenoh's callback, which never raises (Zenoh would only print it)."""

    callback_errors: int

    def _subscribe(self, session: zenoh.Session, key: str, threads: _CallbackThreads | None) -> None:
        self.callback_errors = 0
        self._threads = threads or _CallbackThreads()
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: size check, validation, counting."""
        try:
            self._threads.enter()
            payload = sample.payload
            n = len(payload)
            if n > MAX_PAYLOAD_BYTES:  # not even copied
                self.reject(_too_large(n))  # type: ignore[attr-defined]
            else:
                self.offer(payload.to_bytes())  # type: ignore[attr-defined]
        except Exception:
            self.callback_errors += 1

    def close(self) -> None:
        """Undeclare the subscriber."""
        self._sub.undeclare()


class TargetSubscriber(_Subscription, TargetInbox):
    """The target subscriber (``PREFIX/target``): every sample validated in Zenoh's callback (:class:`TargetInbox`),
    the newest valid one taken by the loop's :meth:`poll` once per tick."""

    def __init__(self, session: zenoh.Session, key: str, warn_interval_s: float = 1.0,
                 threads: _CallbackThreads | None = None) -> None:
        TargetInbox.__init__(self, key, warn_interval_s)
        self._subscribe(session, key, threads)


class CommandSubscriber(_Subscription, CommandInbox):
    """Operator commands (``PREFIX/command``): validated in Zenoh's callback, kept in order for the loop."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 16,
                 threads: _CallbackThreads | None = None) -> None:
        CommandInbox.__init__(self, key, capacity=capacity)
        self._subscribe(session, key, threads)


class StatePublisher:
    """Publishes state messages on ``PREFIX/state`` (best effort: congestion drops, never blocks the loop)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.key = key
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.DATA_HIGH)
        self.published = 0
        self.errors = 0

    def publish(self, payload: bytes) -> None:
        """Put one encoded state message; an error is counted, never raised into the loop."""
        try:
            self._pub.put(payload)
            self.published += 1
        except zenoh.ZError:
            self.errors += 1

    def close(self) -> None:
        """Undeclare the publisher."""
        self._pub.undeclare()


class ZenohIO:
    """The daemon's whole Zenoh side: one session, the target and command subscribers, the state publisher."""

    def __init__(self, zc: ZenohConfig, session: zenoh.Session | None = None) -> None:
        self.config = zc
        self.session = session or open_session(zc)
        self._own_session = session is None
        p = zc.prefix
        self._threads = _CallbackThreads()
        self.target = TargetSubscriber(self.session, f"{p}/target", threads=self._threads)
        self.command = CommandSubscriber(self.session, f"{p}/command", threads=self._threads)
        self.state = StatePublisher(self.session, f"{p}/state")

    def set_realtime(self, priority: int) -> None:
        """Run Zenoh's runtime threads on SCHED_FIFO ``priority`` now and the subscriber callbacks' threads from
        their next callback (the daemon calls it once its loop is on SCHED_FIFO; see the module docstring). Not
        permitted: counted, no error."""
        self._threads.priority = priority
        self._threads.elevate_runtime()

    @property
    def endpoints(self) -> tuple[str, ...]:
        """The endpoints the session was configured to listen on (the file's and the command line's)."""
        return tuple(_endpoint_list(make_config(self.config), "listen/endpoints"))

    def close(self) -> None:
        """Undeclare everything and close the session if we opened it."""
        for ent in (self.target, self.command, self.state):
            with contextlib.suppress(zenoh.ZError):
                ent.close()
        if self._own_session:
            self.session.close()
