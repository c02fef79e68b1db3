"""Fuzzing the target (and command) payload decoders with Hypothesis, through the daemon's own subscriber.

Payloads are arbitrary bytes, arbitrary msgpack documents (nested maps, arrays, strings, binary, integers of any
size, floats with NaN/inf, booleans, nil) and near-valid targets (``{"p": [...]}`` with wrong lengths, NaN, inf,
huge values, booleans, extra keys, odd ``stamp``/``seq``). Each is offered to
:class:`jamesd.zenoh_io.TargetSubscriber` exactly as a received sample: it is accepted (the stored target is then
finite and within ``MAX_TARGET_NORM_M``) or rejected with one of the known reasons, counted once, and no exception
escapes. ``JAMESD_FUZZ_EXAMPLES`` sets the number of examples per test (default 10 000).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jamesd.client import client_config
from jamesd.messages import MAX_TARGET_NORM_M, REASONS, MessageError, decode_command
from jamesd.zenoh_io import TargetSubscriber

EXAMPLES = int(os.environ.get("JAMESD_FUZZ_EXAMPLES", "10000"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])

_scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True)
            | st.text(max_size=8) | st.binary(max_size=8))
_docs = st.recursive(_scalars, lambda c: st.lists(c, max_size=5) | st.dictionaries(
    st.text(max_size=6) | st.sampled_from(["p", "stamp", "seq", "cmd"]), c, max_size=4), max_leaves=12)
_num = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(2**63), 2**63 - 1) | st.booleans()
_near = st.fixed_dictionaries(
    {"p": st.lists(_num, min_size=0, max_size=5) | _scalars},
    optional={"stamp": _num | _scalars, "seq": _num | _scalars, "x": _scalars})


def _packed(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


PAYLOADS = st.binary(max_size=64) | _docs.map(_packed) | _near.map(_packed) | st.binary(min_size=1000, max_size=1100)


@pytest.fixture(scope="module")
def subscriber() -> Iterator[TargetSubscriber]:
    """A real TargetSubscriber on a session without endpoints (nothing leaves this process)."""
    logging.getLogger("jamesd.zenoh_io").setLevel(logging.ERROR)  # the throttled warnings are not under test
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
    reasons = sum(subscriber.reasons.values())
    ok = subscriber.offer(payload)
    if ok:
        assert subscriber.accepted == acc + 1 and subscriber.rejected == rej
        p = subscriber.p
        assert all(math.isfinite(float(v)) for v in p)
        assert math.sqrt(float(p @ p)) <= MAX_TARGET_NORM_M
        assert subscriber.valid
    else:
        assert subscriber.rejected == rej + 1 and subscriber.accepted == acc
        assert sum(subscriber.reasons.values()) == reasons + 1
        assert set(subscriber.reasons) <= set(REASONS)


@FUZZ
@given(payload=st.binary(max_size=32) | _docs.map(_packed)
       | st.dictionaries(st.just("cmd"), _scalars | st.sampled_from(["hold", "resume", "stop"])).map(_packed))
def test_every_command_payload_is_decoded_or_rejected_with_a_reason(payload: bytes) -> None:
    try:
        cmd = decode_command(payload)
    except MessageError as exc:
        assert exc.reason in REASONS
    else:
        assert cmd in ("hold", "resume", "stop")
