"""Golden vectors both ways: every frame of firmware_proto/vectors/*.log decodes to its written meaning and every
meaning encodes to exactly that frame; malformed*.log frames are rejected with the expected reason and counted."""

from __future__ import annotations

import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import can
import pytest

from jamesd.can.protocol import (
    BootloaderReply,
    BootloaderRequest,
    Codec,
    Command,
    DiscoveryReply,
    RawBroadcast,
    Reject,
    Rejected,
    Reply,
    StatusBroadcast,
)

VECTORS = Path(__file__).resolve().parents[1] / "firmware_proto" / "vectors"
GOOD = sorted(p for p in VECTORS.glob("*.log") if not p.name.startswith("malformed"))
BAD = sorted(VECTORS.glob("malformed*.log"))
OURS = (11, 12)


def _load(log: Path) -> tuple[str, list[can.Message], list[dict[str, Any]]]:
    expect = tomllib.loads(log.with_suffix(".expect.toml").read_text())
    frames = list(can.CanutilsLogReader(str(log)))
    assert len(frames) == len(expect["frame"]), f"{log.name}: one meaning per frame"
    assert [f["line"] for f in expect["frame"]] == list(range(1, len(frames) + 1))
    return expect["generation"], frames, expect["frame"]


def _same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, bytes(a.data), a.is_extended_id) == (b.arbitration_id, bytes(b.data), b.is_extended_id)


_STATUS = ("fault0", "fault1", "can_status", "board_status", "mode0", "mode1", "can_tx_errors", "can_rx_errors")


def _check_decoded(codec: Codec, frame: can.Message, want: dict[str, Any]) -> None:
    got = codec.decode(frame)
    kind = want["kind"]
    values = want.get("values", {})
    if kind == "command":
        assert isinstance(got, Command)
        assert (got.name, got.board, got.channel) == (want["name"], want["board"], want["channel"])
        assert dict(zip(got.fields, got.values, strict=True)) == values
    elif kind == "reply":
        assert isinstance(got, Reply)
        assert (got.name, got.board, got.channel, got.data0) == (want["name"], want["board"], want["channel"],
                                                                 frame.data[0])
        assert dict(zip(got.fields, got.values, strict=True)) == values
    elif kind == "broadcast":
        assert got.board == want["board"]
        if isinstance(got, RawBroadcast):
            assert (got.name, got.data.hex()) == (want["name"], want["raw"])
        elif isinstance(got, StatusBroadcast):
            assert type(got).__name__ == "StatusBroadcast" and want["name"] == "STATUS"
            assert {k: getattr(got, k) for k in _STATUS if k in values} == {k: values[k] for k in _STATUS
                                                                            if k in values}
            if "mode0" not in values:
                assert got.mode0 is None and got.mode1 is None
        else:
            spec = codec.gen.broadcast(want["name"])
            typed = tuple(v for v in got[1:] if v is not None)
            assert typed == tuple(values[f] for f in spec.payload.fields), want
    elif kind == "bootloader_request":
        assert got == BootloaderRequest(want["source"], want["destination"], want["code"], bytes(frame.data))
    elif kind == "discovery_reply":
        assert got == DiscoveryReply(want["board"], want["length"], want["board_type"], want["version"],
                                     want["build"])
        assert got.is_g0 == (want["length"] == 4)
    elif kind == "bootloader_reply":
        assert isinstance(got, BootloaderReply) and (got.board, got.code) == (want["board"], want["code"])
    else:
        raise AssertionError(f"unknown kind {kind}")


def _encode(codec: Codec, want: dict[str, Any]) -> list[can.Message]:
    """Every way jamesd can produce the frame that ``want`` describes."""
    kind = want["kind"]
    values = want.get("values", {})
    if kind == "command":
        spec = codec.gen.command(want["name"])
        args = [values[f] for f in spec.request.fields]
        out = [codec.encode(want["name"], want["board"], want["channel"], *args)]
        if want["name"] == "POSITION_MOVE":
            out.append(codec.position_move(want["board"], want["channel"], *args))
        if want["name"] == "VELOCITY_MOVE":
            out.append(codec.velocity_move(want["board"], want["channel"], *args))
        return out
    if kind == "reply":
        spec = codec.gen.command(want["name"])
        assert spec.reply is not None
        return [codec.encode_reply(want["name"], want["board"], want["channel"],
                                   *[values[f] for f in spec.reply.fields])]
    if kind == "broadcast":
        b = codec.gen.broadcast(want["name"])
        if b.variable_length:
            return [codec.encode_broadcast(want["name"], want["board"], bytes.fromhex(want["raw"]))]
        return [codec.encode_broadcast(want["name"], want["board"], *[values[f] for f in b.payload.fields])]
    if kind == "bootloader_request" and want["code"] == 0xFF:
        return [codec.discovery(want["destination"])]
    if kind == "discovery_reply":
        return [codec.encode_discovery_reply(want["board"], want["board_type"], want["version"], want["build"],
                                             want["length"])]
    return []


@pytest.mark.parametrize("log", GOOD, ids=lambda p: p.name)
def test_vectors_decode_to_their_meaning(log: Path) -> None:
    gen, frames, meanings = _load(log)
    codec = Codec(gen, pc_address=0, boards=None if log.name.startswith("g0") else OURS)
    for frame, want in zip(frames, meanings, strict=True):
        _check_decoded(codec, frame, want)
    assert sum(codec.rejected) == 0 and codec.decoded == len(frames)


@pytest.mark.parametrize("log", GOOD, ids=lambda p: p.name)
def test_meanings_encode_to_exactly_the_vector_frames(log: Path) -> None:
    gen, frames, meanings = _load(log)
    codec = Codec(gen, pc_address=0)
    produced = 0
    for frame, want in zip(frames, meanings, strict=True):
        for enc in _encode(codec, want):
            assert _same_frame(enc, frame), f"{log.name} line {want['line']}: {enc} != {frame}"
            produced += 1
    kinds = Counter(w["kind"] for w in meanings)
    assert produced >= len(frames) - kinds["bootloader_reply"]


@pytest.mark.parametrize("log", BAD, ids=lambda p: p.name)
def test_malformed_frames_are_rejected_and_counted(log: Path) -> None:
    gen, frames, meanings = _load(log)
    codec = Codec(gen, pc_address=0, boards=OURS)
    for frame, want in zip(frames, meanings, strict=True):
        got = codec.decode(frame)
        assert isinstance(got, Rejected), f"line {want['line']} ({want['note']}) decoded as {got}"
        assert got.reason is Reject[want["reason"]], f"line {want['line']} ({want['note']})"
    expected = Counter(w["reason"] for w in meanings)
    assert codec.rejections() == dict(expected)
    assert codec.decoded == 0


def test_vectors_cover_every_command_and_broadcast_of_both_generations_that_jamesd_uses() -> None:
    seen: dict[str, set[str]] = {"g1": set(), "g2": set()}
    for log in GOOD:
        gen, _, meanings = _load(log)
        for w in meanings:
            if w["kind"] in ("command", "reply", "broadcast"):
                seen.setdefault(gen, set()).add(w["name"])
    from jamesd.can.boards import commands_sent

    for gen in ("g1", "g2"):
        missing = commands_sent(gen) - seen[gen]
        assert not missing, f"{gen}: commands jamesd sends without a golden vector: {sorted(missing)}"
        broadcasts = set(Codec(gen).gen.broadcasts)
        assert broadcasts <= seen[gen], f"{gen}: broadcasts without a vector: {sorted(broadcasts - seen[gen])}"
