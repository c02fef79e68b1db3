"""Fuzzing the CAN frame codec and the driver's frame handling with Hypothesis.

Every frame is either decoded or rejected with a reason and counted, and no exception escapes. Frames are built
from one random byte string (cheap for Hypothesis to draw and shrink): a flags byte (extended, remote, error, FD,
and whether the identifier follows the protocol's layout ``class<<8 | src<<4 | dst/type`` with the classes and
sources the arm uses — so that the broadcast, polling and bootloader decoders are reached — or is arbitrary),
identifier bytes, then the payload (any length 0..8, 0..64 with FD). ``JAMESD_FUZZ_EXAMPLES`` sets the number of
examples per test (default 10 000).
"""

from __future__ import annotations

import os

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jamesd.can.boards import BoardDriver
from jamesd.can.protocol import Codec, Rejected
from jamesd.config import CanConfig, RobotConfig

EXAMPLES = int(os.environ.get("JAMESD_FUZZ_EXAMPLES", "10000"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
ROBOT = RobotConfig()
_CLASSES = (0, 1, 7)  # polling, periodic (broadcasts), bootloader
_SOURCES = (ROBOT.pc_address, *ROBOT.boards)
FRAME_BYTES = st.binary(min_size=3, max_size=3 + 64)


def frame_from(b: bytes) -> can.Message:
    """The frame a byte string describes (see the module docstring); ``len(b) >= 3``."""
    flags = b[0]
    ext, remote, error, fd = bool(flags & 1), bool(flags & 2), bool(flags & 4), bool(flags & 8)
    if ext:
        ident, rest = int.from_bytes(b[1:5], "little") & 0x1FFFFFFF, b[5:]
    elif flags & 0x30:  # protocol-shaped identifier (3 of 4 frames)
        cls = _CLASSES[b[1] % 3] if b[1] & 0x80 == 0 else b[1] & 7
        src = _SOURCES[(b[1] >> 3) % len(_SOURCES)] if b[1] & 0x40 == 0 else b[2] >> 4
        ident, rest = (cls << 8) | (src << 4) | (b[2] & 0xF), b[3:]
    else:
        ident, rest = int.from_bytes(b[1:3], "little") & 0x7FF, b[3:]
    data = rest[:64 if fd else 8]
    return can.Message(arbitration_id=ident, is_extended_id=ext, data=data, is_fd=fd,
                       is_remote_frame=remote and not fd, is_error_frame=error, check=False)


# one codec per (generation, board filter), reused: the counters are compared before and after each frame
CODECS = {(gen, ours): Codec(gen, ROBOT.pc_address, boards=ROBOT.boards if ours else None)
          for gen in ("g1", "g2") for ours in (False, True)}


@FUZZ
@given(raw=FRAME_BYTES, which=st.integers(0, 3))
def test_codec_decodes_or_rejects_and_counts_every_frame(raw: bytes, which: int) -> None:
    msg = frame_from(raw)
    codec = CODECS[(("g1", "g2")[which & 1], bool(which & 2))]
    rejected, decoded = sum(codec.rejected), codec.decoded
    out = codec.decode(msg)
    if isinstance(out, Rejected):
        assert sum(codec.rejected) == rejected + 1 and codec.decoded == decoded
        assert out.arbitration_id == msg.arbitration_id
    else:
        assert codec.decoded == decoded + 1 and sum(codec.rejected) == rejected


def test_the_fuzzer_reaches_the_decoders() -> None:
    """Frames built by frame_from are not all rejected early: every decoder path is exercised (sanity of the
    generator, over a fixed sample of byte strings)."""
    rng = np.random.default_rng(1)
    codec = Codec("g1", ROBOT.pc_address, boards=ROBOT.boards)
    kinds = set()
    for _ in range(20000):
        raw = bytes([int(rng.integers(0x10, 0x40)) & 0xF0]) + rng.bytes(int(rng.integers(2, 11)))
        kinds.add(type(codec.decode(frame_from(raw))).__name__)
    assert {"PositionBroadcast", "StatusBroadcast", "Reply", "Rejected"} <= kinds, kinds


class _FrameBus:
    """A bus stub that hands the driver a fixed list of received frames (the driver only calls ``recv``)."""

    def __init__(self, msgs: list[can.Message]) -> None:
        self.msgs = list(msgs)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.msgs.pop(0) if self.msgs else None

    def send(self, msg: can.Message) -> bool:
        return True


DRIVER = BoardDriver(_FrameBus([]), ROBOT, CanConfig())  # type: ignore[arg-type]


@settings(FUZZ, max_examples=max(1000, EXAMPLES // 4))  # up to 4 frames per example
@given(raw=st.lists(FRAME_BYTES, min_size=1, max_size=4))
def test_driver_poll_survives_any_frames_and_counts_them(raw: list[bytes]) -> None:
    fb = DRIVER.feedback
    before = fb.frames + fb.rejected
    DRIVER.bus = _FrameBus([frame_from(b) for b in raw])  # type: ignore[assignment]
    DRIVER.poll(1.0)
    assert fb.frames + fb.rejected == before + len(raw)
    assert np.isfinite(fb.q).all()  # any int32 tick count maps to a finite angle
