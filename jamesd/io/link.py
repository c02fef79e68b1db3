"""The daemon's link to vision and operators, whatever carries it: targets in, commands in, state out.

The loop sees a link as three parts (:class:`Link`): ``target`` (a :class:`TargetInbox`: the newest valid target
and the counts of accepted and rejected payloads), ``command`` (a :class:`CommandInbox`: operator commands in
order) and ``state`` (``publish(payload)``). Payloads are validated *as they arrive* (:meth:`TargetInbox.offer`,
:meth:`CommandInbox.offer`, called by the carrier from its own thread: Zenoh's subscriber callback) with the
schemas of :mod:`jamesd.messages`, so only valid targets and commands are kept for the loop, which takes them once
per tick (``poll``). However much garbage arrives, and however fast, it never replaces or hides a valid target or
command, and every payload is counted (``rejected_by``: reason → count). Every carrier rejects and counts the same
way.

Carriers: Zenoh (:class:`jamesd.io.zenoh.ZenohIO`, the daemon's) and :class:`LocalLink` (in-process: the
simulated-time harness and tests hand it the same payload bytes a vision process would publish).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np

from jamesd.loop import Throttle
from jamesd.messages import MessageError, Target, decode_command, decode_target

log = logging.getLogger(__name__)


class TargetInbox:
    """The newest valid target (newest-valid-wins): payloads are offered as they arrive, the loop polls once a tick.

    :meth:`offer` (any thread; the carrier's) validates a payload: a valid one becomes the *pending* target
    (replacing a pending one the loop has not taken yet: counted in ``superseded``), an invalid one is counted in
    ``rejected`` and per reason in ``rejected_by``, logged at most once per ``warn_interval_s``, and changes nothing
    else. :meth:`poll` (the loop's thread) takes the pending target: then ``p`` (an array [3], m) holds it,
    ``stamp``/``seq`` its optional fields and ``received_ns`` when it arrived (``clock_ns``). The counters are
    written under a lock by the offering thread and only read by the loop.
    """

    def __init__(self, key: str = "target", warn_interval_s: float = 1.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.key = key
        self.p = np.zeros(3)
        self.valid = False
        self.stamp: float | None = None
        self.seq: int | None = None
        self.received_ns = 0
        self.accepted = 0  # valid payloads offered
        self.rejected = 0  # invalid payloads offered
        self.rejected_by: dict[str, int] = {}  # rejected payloads per reason (jamesd.messages.REASONS)
        self.superseded = 0  # valid targets replaced by a newer valid one before the loop took them
        self._pending: tuple[Target, int] | None = None
        self._lock = threading.Lock()
        self._warn = Throttle(warn_interval_s)
        self._clock_ns = clock_ns

    @property
    def newest(self) -> np.ndarray | None:
        """The newest valid target [3] (m) the loop has taken, None before the first."""
        return self.p if self.valid else None

    def offer(self, payload: bytes) -> bool:
        """Validate one payload as it arrives (any thread); True when it was a valid target (now pending)."""
        try:
            tgt = decode_target(payload)
        except MessageError as exc:
            self.reject(exc)
            return False
        now = self._clock_ns()
        with self._lock:
            if self._pending is not None:
                self.superseded += 1
            self._pending = (tgt, now)
            self.accepted += 1
        return True

    def reject(self, exc: MessageError) -> None:
        """Count (and, throttled, log) one invalid payload."""
        with self._lock:
            self.rejected += 1
            self.rejected_by[exc.reason] = self.rejected_by.get(exc.reason, 0) + 1
            n = self.rejected
        sup = self._warn.ready(self._clock_ns())
        if sup >= 0:
            log.warning("rejected target payload on %s: %s (%d rejected so far%s)", self.key, exc, n,
                        f", {sup} warnings suppressed" if sup else "")

    def rejections(self) -> tuple[int, dict[str, int]]:
        """The rejected count and a copy of the histogram per reason, consistent with each other."""
        with self._lock:
            return self.rejected, dict(self.rejected_by)

    def poll(self) -> bool:
        """Take the pending target, if one arrived since the last poll; True when there was one (the loop's)."""
        if self._pending is None:  # (read without the lock: a target arriving now is taken at the next poll)
            return False
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return False
        tgt, self.received_ns = pending
        self.p[:] = tgt.p
        self.stamp, self.seq = tgt.stamp, tgt.seq
        self.valid = True
        return True


class CommandInbox:
    """Operator commands in arrival order: :meth:`offer` (any thread) validates each payload as it arrives and keeps
    the valid ones (the newest ``capacity``); :meth:`poll` returns the next one (``hold``/``resume``/``stop``)."""

    def __init__(self, key: str = "command", clock_ns: Callable[[], int] = time.monotonic_ns,
                 capacity: int = 16) -> None:
        self.key = key
        self.rejected = 0
        self.dropped = 0  # valid commands not kept: more than ``capacity`` waiting
        self._pending: deque[str] = deque()
        self._capacity = capacity
        self._lock = threading.Lock()
        self._warn = Throttle(1.0)
        self._clock_ns = clock_ns

    def offer(self, payload: bytes) -> bool:
        """Validate one payload as it arrives (any thread); True when it was a valid command (now waiting)."""
        try:
            cmd = decode_command(payload)
        except MessageError as exc:
            self.reject(exc)
            return False
        with self._lock:
            if len(self._pending) >= self._capacity:
                self._pending.popleft()
                self.dropped += 1
            self._pending.append(cmd)
        return True

    def reject(self, exc: MessageError) -> None:
        """Count (and, throttled, log) one invalid payload."""
        with self._lock:
            self.rejected += 1
        if self._warn.ready(self._clock_ns()) >= 0:
            log.warning("rejected command payload on %s: %s", self.key, exc)

    def poll(self) -> str | None:
        """The next valid command, or None when none is waiting (the loop's)."""
        if not self._pending:
            return None
        with self._lock:
            return self._pending.popleft() if self._pending else None


class StateSink(Protocol):
    """Where the state messages go."""

    def publish(self, payload: bytes) -> None: ...


class Link(Protocol):
    """What the loop needs of its link (see the module docstring).

    ``set_realtime(priority)``: the loop runs on SCHED_FIFO; a carrier whose own threads take the GIL (Zenoh's
    callbacks) puts them on SCHED_FIFO ``priority`` too, so that no ordinary process preempts them while they hold
    it and the loop waits.
    """

    target: TargetInbox
    command: CommandInbox
    state: StateSink
    endpoints: tuple[str, ...]

    def set_realtime(self, priority: int) -> None: ...
    def close(self) -> None: ...


class _LocalStates:
    def __init__(self, keep: int) -> None:
        self.published: deque[bytes] = deque(maxlen=keep)
        self.count = 0

    def publish(self, payload: bytes) -> None:
        self.published.append(payload)
        self.count += 1


class LocalLink:
    """An in-process link: :meth:`put_target` / :meth:`put_command` deliver payload bytes, ``state.published``
    keeps the newest ``keep_states`` state messages the loop published (bytes)."""

    endpoints: tuple[str, ...] = ()

    def __init__(self, keep_states: int = 100_000, clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.target = TargetInbox(clock_ns=clock_ns)
        self.command = CommandInbox(clock_ns=clock_ns)
        self.state = _LocalStates(keep_states)

    def put_target(self, payload: bytes) -> None:
        """A target payload arrives (validated now, as the Zenoh subscriber does: a valid one is taken at the next
        tick unless a newer valid one arrives first)."""
        self.target.offer(bytes(payload))

    def put_command(self, payload: bytes) -> None:
        """A command payload arrives (validated now)."""
        self.command.offer(bytes(payload))

    def set_realtime(self, priority: int) -> None:
        """Nothing: no thread of its own."""

    def close(self) -> None:
        """Nothing to release."""
