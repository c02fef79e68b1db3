"""Fuzzing the target (and command) payload decoders with Hypothesis, through the daemon's own subscriber.

Payloads are arbitrary bytes, msgpack documents (maps, arrays, strings, binary, integers of any size, floats with
NaN/inf, booleans, nil) and near-valid targets (``{"p": [...]}`` with wrong lengths, NaN, inf,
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

_special = st.sampled_from([0.0, -0.0, 0.25, -0.3, 1e308, -1e308, 5.0, 5.0000001, float("nan"), float("inf"),
                             float("-inf"), 2**63 - 1, -(2**63), 2**64 - 1, True, False, None, "0.1", b"\x00"])
_scalars = (_special | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=4)
            | st.binary(max_size=4))
_keys = st.sampled_from(["p", "stamp", "seq", "cmd", "P", "", "x"]) | st.text(max_size=3)
# shallow documents (deep nesting costs Hypothesis time and reaches nothing new: the decoder looks one level down)
_docs = (st.dictionaries(_keys, _scalars | st.lists(_scalars, max_size=4), max_size=4)
         | st.lists(_scalars, max_size=4) | _scalars)
_near = st.fixed_dictionaries(
    {"p": st.lists(_special | st.floats(-6.0, 6.0), min_size=0, max_size=5) | _scalars},
    optional={"stamp": _scalars, "seq": _scalars, "x": _scalars})


def _packed(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


PAYLOADS = (st.binary(max_size=48) | _docs.map(_packed) | _near.map(_packed)
            | st.tuples(st.integers(1000, 1040), st.binary(min_size=1, max_size=1)).map(
                lambda nb: (nb[1] * nb[0])[:nb[0]]))  # around MAX_PAYLOAD_BYTES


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


@settings(FUZZ, max_examples=max(1000, EXAMPLES // 4))
@given(payload=st.binary(max_size=32) | _docs.map(_packed)
       | st.dictionaries(st.just("cmd"), _scalars | st.sampled_from(["hold", "resume", "stop"])).map(_packed))
def test_every_command_payload_is_decoded_or_rejected_with_a_reason(payload: bytes) -> None:
    try:
        cmd = decode_command(payload)
    except MessageError as exc:
        assert exc.reason in REASONS
    else:
        assert cmd in ("hold", "resume", "stop")
