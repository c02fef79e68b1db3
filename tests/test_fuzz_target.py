"""Fuzzing the target (and command) payload decoders with Hypothesis, through the daemon's own subscriber.

Payloads are arbitrary bytes, msgpack documents (maps, arrays, strings, binary, 64-bit integers, any double
including NaN/inf, booleans, nil; built by :func:`doc_from` from one random byte string, cheap for Hypothesis) and
near-valid targets (``{"p": [...]}`` with wrong lengths, NaN, inf,
huge values, booleans, extra keys, odd ``stamp``/``seq``). Each is offered to
:class:`jamesd.io.zenoh.TargetSubscriber` exactly as a received sample: it is accepted (the stored target is then
finite and within ``MAX_TARGET_NORM_M``) or rejected with one of the known reasons, counted once, and no exception
escapes. ``JAMESD_FUZZ_EXAMPLES`` sets the number of examples per test (default 10 000).
"""

from __future__ import annotations

import logging
import math
import os
import struct
from collections.abc import Iterator

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jamesd.io.zenoh import TargetSubscriber
from jamesd.messages import MAX_TARGET_NORM_M, REASONS, MessageError, decode_command
from jamesd_client import client_config

EXAMPLES = int(os.environ.get("JAMESD_FUZZ_EXAMPLES", "10000"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

_SPECIAL: tuple[object, ...] = (0.0, -0.0, 0.25, -0.3, 1e308, -1e308, 5.0, 5.0000001, float("nan"), float("inf"),
                                 float("-inf"), 2**63 - 1, -(2**63), 2**64 - 1, True, False, None, "0.1", b"\x00")
_KEYS = ("p", "stamp", "seq", "cmd", "P", "", "x")


class _Reader:
    """Reads a byte string front to back (zeros once exhausted): Hypothesis draws one string, cheap to generate
    and to shrink, and :func:`doc_from` turns it into a document."""

    def __init__(self, b: bytes) -> None:
        self.b, self.i = b, 0

    def take(self, n: int) -> bytes:
        out = self.b[self.i:self.i + n]
        self.i += n
        return out + bytes(n - len(out))

    def byte(self) -> int:
        return self.take(1)[0]


def _value(r: _Reader, depth: int) -> object:
    c = r.byte()
    kind = c % 10
    if kind == 0:
        return _SPECIAL[(c >> 4) % len(_SPECIAL)]
    if kind == 1:
        return None if c & 0x10 else bool(c & 0x20)
    if kind == 2:
        return int.from_bytes(r.take(8), "little", signed=bool(c & 0x10))
    if kind == 3:
        return struct.unpack("<d", r.take(8))[0]  # any double: NaN payloads, inf, subnormals
    if kind == 4:
        return r.take((c >> 4) % 6).decode("latin-1")
    if kind == 5:
        return r.take((c >> 4) % 6)
    if kind in (6, 7) and depth < 2:
        return [_value(r, depth + 1) for _ in range((c >> 4) % 6)]
    if kind in (8, 9) and depth < 2:
        return {(_KEYS[r.byte() % len(_KEYS)] if c & 0x10 else r.take(2).decode("latin-1")): _value(r, depth + 1)
                for _ in range((c >> 5) % 5)}
    return struct.unpack("<f", r.take(4))[0]


def doc_from(b: bytes) -> bytes:
    """A msgpack payload from a byte string: half of them near-valid targets (``{"p": [...]}`` with 0..5 elements
    and optional ``stamp``/``seq``/unknown keys), the rest any document of depth ≤ 2."""
    r = _Reader(b)
    head = r.byte()
    if head & 1:
        obj: object = _value(r, 0)
    else:
        p = [(_SPECIAL[r.byte() % len(_SPECIAL)] if r.byte() & 3 == 0 else (r.byte() - 128) / 100.0)
             for _ in range((head >> 1) % 6)]
        obj = {"p": p if head & 0x40 == 0 else _value(r, 1)}
        if head & 0x10:
            obj["stamp"] = _value(r, 1)
        if head & 0x20:
            obj["seq"] = _value(r, 1)
        if head & 0x80:
            obj[_KEYS[r.byte() % len(_KEYS)]] = _value(r, 1)
    return msgpack.packb(obj, use_bin_type=True)


PAYLOADS = (st.binary(max_size=48) | st.binary(max_size=48).map(doc_from)
            | st.tuples(st.integers(1000, 1040), st.binary(min_size=1, max_size=1)).map(
                lambda nb: (nb[1] * nb[0])[:nb[0]]))  # around MAX_PAYLOAD_BYTES


@pytest.fixture(scope="module")
def subscriber() -> Iterator[TargetSubscriber]:
    """A real TargetSubscriber on a session without endpoints (nothing leaves this process)."""
    logging.getLogger("jamesd.io.link").setLevel(logging.ERROR)  # the throttled warnings are not under test
    session = zenoh.open(client_config(connect=()))
    sub = TargetSubscriber(session, "fuzz/arm/target")
    yield sub
    sub.close()
    session.close()


@FUZZ
@given(payload=PAYLOADS)
def test_every_target_payload_is_accepted_or_rejected_and_counted(subscriber: TargetSubscriber,
                                                                    payload: bytes) -> None:
    acc, rej = subscriber.accepted, subscriber.rejected
    reasons = sum(subscriber.rejected_by.values())
    ok = subscriber.offer(payload)
    taken = subscriber.poll()
    assert taken is ok  # only a valid target is ever pending
    if ok:
        assert subscriber.accepted == acc + 1 and subscriber.rejected == rej
        p = subscriber.p
        assert all(math.isfinite(float(v)) for v in p)
        assert math.sqrt(float(p @ p)) <= MAX_TARGET_NORM_M
        assert subscriber.valid
    else:
        assert subscriber.rejected == rej + 1 and subscriber.accepted == acc
        assert sum(subscriber.rejected_by.values()) == reasons + 1
        assert set(subscriber.rejected_by) <= set(REASONS)


@settings(FUZZ, max_examples=max(1000, EXAMPLES // 4))
@given(payload=st.binary(max_size=32) | st.binary(max_size=32).map(doc_from)
       | st.sampled_from(["hold", "resume", "stop", "HOLD", "", "stop "]).map(lambda c: msgpack.packb({"cmd": c})))
def test_every_command_payload_is_decoded_or_rejected_with_a_reason(payload: bytes) -> None:
    try:
        cmd = decode_command(payload)
    except MessageError as exc:
        assert exc.reason in REASONS
    else:
        assert cmd in ("hold", "resume", "stop")


def test_the_generator_reaches_acceptance_and_the_rejection_reasons() -> None:
    """Sanity of :func:`doc_from` over a fixed sample: targets are accepted and rejected for most reasons."""
    import random

    from jamesd.messages import decode_target

    rng = random.Random(3)
    seen = set()
    for _ in range(20000):
        payload = doc_from(rng.randbytes(rng.randrange(0, 48)))
        try:
            decode_target(payload)
            seen.add("accepted")
        except MessageError as exc:
            seen.add(exc.reason)
    assert {"accepted", "not_map", "unknown_key", "missing_key", "bad_type", "bad_length", "non_finite",
            "out_of_range"} <= seen, seen
