"""CAN frame length arithmetic used by benchmarks/busload.py."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from jamesd.can import busload


def test_stuff_count_basics() -> None:
    assert busload.stuff_count([0] * 4) == 0
    assert busload.stuff_count([0] * 5) == 1
    # after a stuff bit (1) the run restarts: 0x5 then 4 more zeros -> the stuffed 1 is followed by 0000 (no stuff)
    assert busload.stuff_count([0] * 9) == 1
    assert busload.stuff_count([0] * 10) == 2
    assert busload.stuff_count([1, 0] * 20) == 0


def test_crc15_of_zero_stream_is_zero() -> None:
    assert busload.crc15([0] * 40) == 0


def test_crc15_detects_single_bit_errors() -> None:
    base = busload._frame_bits(0x10B, bytes([1, 2, 3, 4]))
    ref = busload.crc15(base)
    for i in range(len(base)):
        flipped = list(base)
        flipped[i] ^= 1
        assert busload.crc15(flipped) != ref


def test_worst_case_known_values() -> None:
    assert busload.worst_case_bits(8) == 135
    assert busload.worst_case_bits(0) == 55


@settings(max_examples=500, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_exact_length_between_unstuffed_and_worst_case(arb: int, data: bytes) -> None:
    n = busload.frame_bits(arb, data)
    assert 47 + 8 * len(data) <= n <= busload.worst_case_bits(len(data))


def test_load_of_one_frame_per_ms() -> None:
    # a 135-bit worst-case frame every millisecond on 1 Mbit/s is 13.5 % of the bus
    assert abs(busload.load([(0x0B, bytes(8), 1000.0)], worst_case=True) - 0.135) < 1e-12
