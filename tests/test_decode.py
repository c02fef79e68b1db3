"""``jamesd decode LOG``: every golden-vector frame and every frame of a real recording to one readable line, with
the configuration's units; and stock ``cantools decode`` with the DBC reads every broadcast of the same recording."""

from __future__ import annotations

import io
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import can
import pytest

from jamesd.can import decode
from jamesd.can.protocol import Codec
from jamesd.config import Config

ROOT = Path(__file__).resolve().parents[1]
VECTORS = ROOT / "firmware_proto" / "vectors"
JOINTS = Config().robot.joints


def run(argv: list[str]) -> list[str]:
    out = io.StringIO()
    assert decode.main(argv, out) == 0
    return out.getvalue().splitlines()


def one(msg: can.Message, gen: str = "g1", history: tuple[can.Message, ...] = ()) -> str:
    """The text jamesd decode prints for ``msg`` (after ``history``)."""
    dec = decode.LogDecoder(Config(), gen)
    for m in history:
        dec.line(decode.LogFrame(0, m, "T"), 0.0)
    return dec.line(decode.LogFrame(0, msg, "R"), msg.timestamp)


@pytest.mark.parametrize("log", sorted(VECTORS.glob("*.log")), ids=lambda p: p.name)
def test_every_vector_frame_is_one_line_with_its_meaning(log: Path) -> None:
    expect = tomllib.loads(log.with_suffix(".expect.toml").read_text())
    gen = "g1" if expect["generation"] == "g0" else expect["generation"]
    lines = run([str(log), "--firmware", gen])
    assert len(lines) == len(expect["frame"])
    for line, want in zip(lines, expect["frame"], strict=True):
        kind = want["kind"]
        where = f"{log.name} line {want['line']}: {line}"
        if kind == "rejected" and want["reason"] == "FOREIGN_SOURCE":  # shown, and said to be foreign
            assert "not decoded" not in line and line.endswith("(a board not in the configuration)"), where
        elif kind == "rejected":
            assert f"not decoded ({want['reason']})" in line or "boards ignore it" in line, where
        elif kind in ("command", "reply", "broadcast"):
            assert f" {want['name']}" in line and "not decoded" not in line, where
            if kind != "broadcast":
                joint = next((j.name for j in JOINTS if (j.board, j.channel) == (want["board"], want["channel"])),
                             f"ch{want['channel']}")
                assert f"board {want['board']} {joint} " in line, where
        elif kind == "discovery_reply":
            assert "discovery reply" in line and f"0x{want['version']:04X}" in line, where
            assert ("G0 (refused" in line) == (want["length"] == 4), where
        elif kind == "bootloader_request":
            assert "bootloader" in line, where
        elif kind == "bootloader_reply":
            assert "bootloader reply" in line, where


def test_positions_speeds_and_currents_are_in_the_configurations_units() -> None:
    c = Codec("g1")
    q0, q1 = JOINTS[0], JOINTS[1]
    ticks0, ticks1 = round(q0.ticks(12.5)), round(q1.ticks(-40.0))
    text = one(c.encode_broadcast("POSITION", 11, ticks0, ticks1))
    assert f"q0 12.500 deg ({ticks0} ticks), q1 -40.000 deg ({ticks1} ticks)" in text
    # VELOCITY broadcast (G1: ticks/ms): 20 ticks/ms on q0 = 20000 ticks/s = 15.854 board deg/s, model sign -1
    text = one(c.encode_broadcast("VELOCITY", 11, 20, 0, 0, 0))
    assert f"q0 {-20000 / q0.encoder:.3f} deg/s (20)" in text
    text = one(c.encode("POSITION_MOVE", 11, 1, ticks1, 400))  # speed unit 10 ticks/s
    assert f"to board 11 q1 POSITION_MOVE position -40.000 deg ({ticks1} ticks), speed {4000 / q1.encoder:.3f} deg/s" \
        in text
    text = one(c.encode_broadcast("PID_VAL", 12, 1333, -400))
    assert "q2 1333 (100.0 % PWM), q3 -400 (-30.0 % PWM)" in text
    text = one(c.encode_broadcast("CURRENT", 12, 250, -30, 13, 0))
    assert f"q2 250 mA pos error {-13 / JOINTS[2].encoder:.3f} deg (13 ticks), q3 -30 mA" in text
    text = one(c.encode_broadcast("STATUS", 12, 0x08, 0, 0x00, 0, 0x02, 0x00))
    assert "q2 overcurrent, q3 ok; can bus_off; board ok" in text


def test_velocity_move_follows_the_shift_the_log_sets() -> None:
    c = Codec("g1")
    q3 = JOINTS[3]
    frame = c.encode("VELOCITY_MOVE", 12, 1, 100, 5)
    default = one(frame)  # robot.vel_shift = 4: velocity = ticks/s / 1000 * 16
    assert f"velocity {math.copysign(100 * 1000 / 16 / q3.encoder, q3.sign):.3f} deg/s (100)" in default
    shifted = one(frame, history=(c.encode("SET_VEL_SHIFT", 12, 1, 6),))
    assert f"velocity {math.copysign(100 * 1000 / 64 / q3.encoder, q3.sign):.3f} deg/s (100)" in shifted


def test_the_g2_probe_on_g1_boards_is_named_not_rejected() -> None:
    probe = Codec("g2").encode("GET_FIRMWARE_VERSION", 11, 0, 1, 1)
    assert "GET_FIRMWARE_VERSION" in one(probe) and "G1 boards ignore it" in one(probe)


@pytest.mark.parametrize("text, ident, data, direction", [
    ("(1700000000.500000) can0 1B2#3505EFFF R", 0x1B2, b"\x35\x05\xef\xff", "R"),
    ("(1700000000.500000) vcan0 00B#1E", 0x00B, b"\x1e", ""),
    ("(0.000100)  can0  1B2   [4]  35 05 EF FF", 0x1B2, b"\x35\x05\xef\xff", ""),
    ("  can0  7B0   [5]  FF 02 01 11 01", 0x7B0, b"\xff\x02\x01\x11\x01", ""),
])
def test_candump_log_and_screen_formats(text: str, ident: int, data: bytes, direction: str) -> None:
    f = decode.parse_candump(text)
    assert f is not None and f.msg.arbitration_id == ident and bytes(f.msg.data) == data and f.direction == direction


def test_lines_that_are_not_frames_are_kept_as_comments() -> None:
    items = list(decode.read_candump(["garbage\n", "\n", "(1.0) can0 1B2#3505EFFF R\n", "(1.0) can0 1B2##0112\n"]))
    assert items[0] == "garbage" and isinstance(items[1], decode.LogFrame) and isinstance(items[2], str)


def test_unreadable_log_and_bad_config_exit_codes(tmp_path: Path, capsys) -> None:
    assert decode.main([str(tmp_path / "none.log")]) == 1
    assert "cannot read" in capsys.readouterr().err
    bad = tmp_path / "c.toml"
    bad.write_text("[robot]\nnope = 1\n")
    assert decode.main([str(VECTORS / "g1_broadcasts.log"), "--config", str(bad)]) == 2


# -- the path a user takes: a recording of the real daemon ------------------------------------------------------

@pytest.fixture(scope="module", params=["g1", "g2"])
def recording(request, tmp_path_factory) -> tuple[str, Path]:
    from tests.zenoh_helpers import endpoint, free_port

    d = tmp_path_factory.mktemp(f"rec_{request.param}")
    r = subprocess.run([sys.executable, "-m", "jamesd.cli", "--virtual", "--firmware", request.param, "--no-rt",
                        "--max-stall-periods", "1000",
                        "--no-status", "--duration", "1.5", "--record", str(d), "--zenoh-listen",
                        endpoint(free_port())], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return request.param, d


def test_jamesd_decode_reads_every_frame_of_a_recording(recording: tuple[str, Path]) -> None:
    gen, d = recording
    n = sum(1 for _ in can.CanutilsLogReader(str(d / "can.log")))
    r = subprocess.run([sys.executable, "-m", "jamesd.cli", "decode", str(d), "--summary"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == n > 300
    assert not [ln for ln in lines if "not decoded" in ln]
    assert f"frames ({gen})" in r.stderr
    assert any(" POSITION_MOVE " in ln or " VELOCITY_MOVE " in ln for ln in lines)
    assert any("POSITION     q0" in ln for ln in lines)
    with (d / "can.log").open() as f:  # the same from standard input (candump -L can0 | jamesd decode -)
        piped = subprocess.run([sys.executable, "-m", "jamesd.cli", "decode", "-", "--config", str(d / "config.toml"),
                                "--firmware", gen], stdin=f, capture_output=True, text=True, timeout=120)
    assert piped.stdout.splitlines() == lines


def test_stock_cantools_decodes_every_broadcast_of_a_recording(recording: tuple[str, Path]) -> None:
    gen, d = recording
    dbc = ROOT / "firmware_proto" / ("james_mc.dbc" if gen == "g1" else "james_mc_g2.dbc")
    with (d / "can.log").open() as f:
        r = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc)], stdin=f,
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if "::" in ln]
    wrong = [ln for ln in lines if "Wrong data size" in ln or "Unknown frame id" in ln]
    ident = [ln.split()[2].split("#")[0] for ln in wrong]
    # only polling commands/replies (class 0: ids 0x00b / 0x0b0) are left to jamesd decode
    assert all(int(i, 16) >> 8 == 0 for i in ident), sorted(set(ident))
    broadcasts = [ln for ln in lines if int(ln.split()[2].split("#")[0], 16) >> 8 == 1]
    assert len(broadcasts) > 200 and not [ln for ln in broadcasts if "Wrong data size" in ln]
