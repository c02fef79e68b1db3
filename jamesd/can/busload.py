"""CAN 2.0A bus-load arithmetic: the exact on-wire length of a frame (CRC-15 and bit stuffing) and the load of a
periodic frame set.

A standard (11-bit) data frame is SOF, 11 identifier bits, RTR, IDE, r0, 4 DLC bits, 8·n data bits and a 15-bit
CRC — the ``34 + 8n`` bits subject to stuffing (a complementary bit after five equal ones) — followed by the fixed
CRC delimiter, ACK slot and delimiter, 7 EOF bits and the 3-bit interframe space (13 bits). Unstuffed that is
``47 + 8n`` bits; the worst case adds ``floor((34 + 8n − 1) / 4)`` stuff bits (135 bits for n = 8).
"""

from __future__ import annotations

from collections.abc import Iterable

CRC15_POLY = 0x4599  # CAN's CRC-15 generator x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1
FIXED_TAIL_BITS = 13  # CRC delimiter 1 + ACK 2 + EOF 7 + intermission 3


def _frame_bits(arbitration_id: int, data: bytes) -> list[int]:
    """The stuffable bit sequence SOF .. data of a standard data frame (without CRC)."""
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"not an 11-bit identifier: {arbitration_id:#x}")
    if len(data) > 8:
        raise ValueError(f"a classic CAN frame carries at most 8 bytes, not {len(data)}")
    bits = [0]  # SOF (dominant)
    bits += [(arbitration_id >> (10 - i)) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR (data frame), IDE (standard), r0
    n = len(data)
    bits += [(n >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    return bits


def crc15(bits: Iterable[int]) -> int:
    """CAN CRC-15 of a bit sequence (MSB first)."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def stuff_count(bits: Iterable[int]) -> int:
    """Number of stuff bits the transmitter inserts into ``bits`` (five equal bits → one complementary bit)."""
    count = 0
    run = 0
    last = -1
    for b in bits:
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the stuff bit starts the next run
    return count


def frame_bits(arbitration_id: int, data: bytes) -> int:
    """Exact on-wire length (bits) of a standard data frame, interframe space included."""
    bits = _frame_bits(arbitration_id, bytes(data))
    crc = crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    return len(bits) + stuff_count(bits) + FIXED_TAIL_BITS


def worst_case_bits(dlc: int) -> int:
    """Worst-case on-wire length (bits) of a standard data frame with ``dlc`` bytes (Davis et al., 2007)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc must be 0..8, not {dlc}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def load(frames_per_second: Iterable[tuple[int, bytes, float]], bitrate: float = 1e6,
         worst_case: bool = False) -> float:
    """Bus load (fraction of the bit rate) of periodic frames ``(arbitration_id, data, rate_hz)``."""
    total = 0.0
    for arb, data, rate in frames_per_second:
        bits = worst_case_bits(len(data)) if worst_case else frame_bits(arb, data)
        total += bits * rate
    return total / bitrate
