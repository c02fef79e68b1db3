"""The board driver against a scripted peer on the python-can virtual bus: the exact bring-up / command / stop frame
sequence for G1 and G2, feedback, and the refusals (silent board, G0, read-back mismatch, format error).

The peer parses frames by hand (struct, facts §2/§4 numbers), independently of jamesd's codec; the expected frame
sequences are written from the issue's bring-up order and the robot configuration."""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
import threading
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jamesd.can.boards import (
    CREEP_SPEED_DEG_S,
    POSITION_JUMP_DEG,
    STALL_DEG,
    STALL_PWM_FRACTION,
    STALL_S,
    BoardDriver,
    BoardError,
    commands_sent,
    replan_speed_factor,
)
from jamesd.can.bus import CanBus
from jamesd.can.canlog import CanLog
from jamesd.can.protocol import (
    BootloaderRequest,
    Codec,
    Command,
    PidBroadcast,
    PositionBroadcast,
    RawBroadcast,
    Rejected,
    Reply,
    StatusBroadcast,
    VelocityBroadcast,
)
from jamesd.config import CanConfig, JointConfig, LoopConfig, RobotConfig

_channels = itertools.count()

# setter code -> (struct format, firmware default) ; getter = setter + 1
SETTERS = {64: ("i", -5000), 66: ("i", 5000), 30: ("h", 10), 32: ("h", 40), 34: ("h", 0), 36: ("h", 0x7FFF),
           38: ("h", 0), 40: ("h", 3), 42: ("h", 0)}
START_TICKS = {11: (-60000, 120000), 12: (40000, -200000)}  # inside Table I


class ScriptedBoards:
    """Boards 11 and 12 as a script: discovery, setters stored, GETs answered, mask -> one POSITION broadcast."""

    def __init__(self, channel: str, gen: str = "g1", silent: tuple[int, ...] = (), g0: bool = False,
                 ignore: tuple[int, ...] = (), vel_shift_len: int | None = None) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.gen, self.silent, self.g0, self.ignore = gen, silent, g0, ignore
        self.vel_shift_len = vel_shift_len or (2 if gen == "g1" else 3)
        self.log: list[tuple[int, bytes]] = []
        self.values: dict[tuple[int, int, int], int] = {}
        self.mode: dict[tuple[int, int], int] = {}
        self.error: dict[tuple[int, int], int] = {}
        self.mask: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.005)
            if msg is not None:
                self._handle(msg.arbitration_id, bytes(msg.data))

    def _send(self, aid: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))

    def _handle(self, aid: int, d: bytes) -> None:
        self.log.append((aid, d))
        cls, src, dst = aid >> 8, (aid >> 4) & 0xF, aid & 0xF
        if dst not in (11, 12) or dst in self.silent:
            return
        if cls == 7 and d == b"\xff":
            version = {11: 0x0112, 12: 0x0113}[dst] if self.gen == "g1" else 0x0150
            reply = bytes([0xFF, 0, version >> 8, version & 0xFF]) if self.g0 else bytes(
                [0xFF, 2, version >> 8, version & 0xFF, 9])
            self._send(0x700 | dst << 4 | src, reply)
            return
        if cls != 0 or not d:
            return
        code, ch = d[0] & 0x7F, d[0] >> 7
        key = (dst, ch)
        reply_id = dst << 4 | src
        if code in SETTERS and code not in self.ignore:
            fmt = "<" + SETTERS[code][0]
            if len(d) == 1 + struct.calcsize(fmt):
                self.values[(dst, ch, code)] = struct.unpack_from(fmt, d, 1)[0]
            else:
                self.error[key] = 3
        elif code - 1 in SETTERS and len(d) == 1:
            fmt, default = SETTERS[code - 1]
            self._send(reply_id, d[:1] + struct.pack("<" + fmt, self.values.get((dst, ch, code - 1), default)))
        elif code == 60:
            self._send(reply_id, d[:1] + bytes([0, self.error.get(key, 0)]))
        elif code == 74 and len(d) != self.vel_shift_len:  # frame length the board accepts
            self.error[key] = 3
        elif code == 91 and self.gen == "g2":
            self._send(reply_id, d[:1] + bytes([2, 1, 0x50, 48, 1, 1, int(d[1:3] == b"\x01\x01")]))
        elif code == 73:
            self.mask[dst] = struct.unpack_from("<I", d, 1)[0]
            if self.mask[dst] & 0x01:
                self._send(0x100 | dst << 4 | 1, struct.pack("<ii", *START_TICKS[dst]))
        elif code == 1 and self.gen == "g1":
            self.mode[key] = 1
        elif code == 2 and self.gen == "g1":
            self.mode[key] = 0
        elif code == 9 and self.gen == "g2":
            self.mode[key] = d[1]
        elif code == 7:
            mode = self.mode.get(key, 0)
            self._send(reply_id, d[:1] + (bytes([mode]) if self.gen == "g1" else bytes([mode, 0])))

    def broadcast(self, aid: int, data: bytes) -> None:
        """Send a frame as a board would (from the test thread)."""
        self._send(aid, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.bus.shutdown()


@pytest.fixture
def channel() -> str:
    return f"boards-{next(_channels)}"


def _driver(channel: str, **can_kw: object) -> tuple[BoardDriver, CanBus]:
    bus = CanBus(can.Bus(interface="virtual", channel=channel))
    # a generous reply timeout: on a loaded machine the scripted peer's thread can answer after the 20 ms default,
    # and the driver's retry would then add a frame to the exact sequences these tests compare
    can_kw.setdefault("reply_timeout_s", 0.25)
    cfg = CanConfig(interface="virtual", channel=channel, stop_settle_s=0.01, **can_kw)  # type: ignore[arg-type]
    return BoardDriver(bus, RobotConfig(), cfg), bus


@pytest.fixture
def peer_factory(channel: str) -> Iterator:
    peers: list[ScriptedBoards] = []

    def make(**kw: object) -> ScriptedBoards:
        p = ScriptedBoards(channel, **kw)  # type: ignore[arg-type]
        peers.append(p)
        return p

    yield make
    for p in peers:
        p.close()


def _wait_log(peer: ScriptedBoards, n: int) -> list[tuple[int, bytes]]:
    for _ in range(400):
        if len(peer.log) >= n:
            break
        threading.Event().wait(0.005)
    return list(peer.log)


def _f(aid: int, *parts: bytes | int) -> tuple[int, bytes]:
    out = b""
    for p in parts:
        out += bytes([p]) if isinstance(p, int) else p
    return (aid, out)


def _limits(robot: RobotConfig) -> list[tuple[int, int]]:
    out = []
    for j in robot.joints:
        ends = sorted(((j.sign * q + j.offset) + j.zero) * j.encoder for q in (j.q_min, j.q_max))
        out.append((math.ceil(ends[0]), math.floor(ends[1])))
    return out


def _expected_bring_up(gen: str) -> list[tuple[int, bytes]]:
    robot = RobotConfig()
    ids = {11: 0x00B, 12: 0x00C}
    seq: list[tuple[int, bytes]] = []
    for b in (11, 12):
        seq.append(_f(0x700 | b, 0xFF))                     # discovery, before anything is enabled
        seq.append(_f(ids[b], 91, 1, 1))                    # GET_FIRMWARE_VERSION probe (G2 answers)
    axis = [(j.board, 0x80 if j.channel else 0) for j in robot.joints]
    for b, ax in axis:
        seq.append(_f(ids[b], 60 | ax))                     # GET_ERROR_STATUS before configuring
    for i, j in enumerate(robot.joints):
        b, ax = axis[i]
        lo, hi = _limits(robot)[i]
        p = j.pid
        vals = [(64, "i", lo), (66, "i", hi), (30, "h", p.kp), (32, "h", p.kd), (34, "h", p.ki), (36, "h", p.ilim),
                (38, "h", p.offset), (40, "h", p.scale), (42, "h", p.tlim)]
        for code, fmt, v in vals:
            seq.append(_f(ids[b], code | ax, struct.pack("<" + fmt, v)))
        seq.append(_f(ids[b], 74 | ax, struct.pack("<B" if gen == "g1" else "<h", 4)))   # SET_VEL_SHIFT
        if gen == "g2":
            seq.append(_f(ids[b], 86 | ax, struct.pack("<h", 50)))                      # SET_VEL_TIMEOUT
        for code, _, _ in vals:
            seq.append(_f(ids[b], (code + 1) | ax))                                     # read back
        seq.append(_f(ids[b], 60 | ax))
    for b in (11, 12):
        seq.append(_f(ids[b], 73, struct.pack("<I", 0x47)))  # POSITION|PID_VAL|STATUS|VELOCITY
    for b, ax in axis:
        if gen == "g1":
            seq += [_f(ids[b], 5 | ax), _f(ids[b], 1 | ax)]  # ENABLE_PWM_PAD, CONTROLLER_RUN
        else:
            seq.append(_f(ids[b], 9 | ax, 2))                # SET_CONTROL_MODE velocity (auto on G2)
        seq.append(_f(ids[b], 7 | ax))                       # GET_CONTROL_MODE
    return seq


def _expected_stop(gen: str) -> list[tuple[int, bytes]]:
    robot = RobotConfig()
    ids = {11: 0x00B, 12: 0x00C}
    seq = []
    for j in robot.joints:
        ax = 0x80 if j.channel else 0
        if gen == "g1":
            acc = max(1, round(j.encoder * 200.0 * 16 / 1e6))
            seq.append(_f(ids[j.board], 28 | ax, struct.pack("<hh", 0, acc)))
        else:
            seq.append(_f(ids[j.board], 46 | ax))
    for j in robot.joints:
        ax = 0x80 if j.channel else 0
        if gen == "g1":
            seq += [_f(ids[j.board], 2 | ax), _f(ids[j.board], 6 | ax)]
        else:
            seq.append(_f(ids[j.board], 9 | ax, 0))
    seq += [_f(0x00B, 73, struct.pack("<I", 0x01)), _f(0x00C, 73, struct.pack("<I", 0))]
    return seq


def test_g1_bring_up_command_stop_exact_frame_sequence(channel: str, peer_factory) -> None:
    peer = peer_factory(gen="g1")
    driver, bus = _driver(channel, lookahead_s=0.05)  # the T_look this test's frames are written for
    info = driver.bring_up()
    assert {b: (i.generation, i.version) for b, i in info.items()} == {11: ("g1", 0x0112), 12: ("g1", 0x0113)}
    assert driver.mode == "position" and driver.enabled
    expected = _expected_bring_up("g1")
    assert _wait_log(peer, len(expected)) == expected

    # feedback: positions from the scripted broadcast on SET_BCAST_POLICY, in model radians
    robot = RobotConfig()
    fb = driver.poll(now=10.0)
    ticks = [START_TICKS[j.board][j.channel] for j in robot.joints]
    want_q = [math.radians(j.q_from_ticks(t)) for j, t in zip(robot.joints, ticks, strict=True)]
    np.testing.assert_allclose(fb.q, want_q, atol=1e-12)

    # one tick of position streaming: POSITION_MOVE to q + qdot*T_look at the matching speed
    q = np.array(want_q) + np.radians([1.0, -1.0, 0.5, 0.0])
    qdot = np.radians([10.0, -5.0, 25.0, 0.0])  # j3 at rest: factor 1
    n_before = len(peer.log)
    assert driver.command(qdot, q, now=10.01) == 4
    got = _wait_log(peer, n_before + 4)[n_before:]
    look = 0.05
    r = replan_speed_factor(LoopConfig().period_ms * 1e-3, look)  # the default command period
    assert 0.6 < r < 0.65
    for (aid, data), j, qi, vi, t0 in zip(got, robot.joints, q, qdot, ticks, strict=True):
        target = j.ticks(math.degrees(qi + vi * look))
        creep = min(1.0, abs(math.degrees(vi)) / CREEP_SPEED_DEG_S)  # below it the factor blends to 1 at rest
        speed_ticks = (r + (1 - r) * (1 - creep)) * max(abs(math.degrees(vi)) * j.encoder, abs(target - t0) / look)
        lo, hi = sorted((j.ticks(j.q_min), j.ticks(j.q_max)))
        assert lo <= target <= hi
        assert aid == {11: 0x00B, 12: 0x00C}[j.board]
        assert data == bytes([27 | (0x80 if j.channel else 0)]) + struct.pack(
            "<ih", round(target), max(1, round(speed_ticks / 10)))
    # stop and close: zero velocity, idle, PWM off, masks (board 11 keeps POSITION for board 12's decoupling)
    n_before = len(peer.log)
    driver.close()
    stop = _expected_stop("g1")
    assert _wait_log(peer, n_before + len(stop))[n_before:] == stop
    assert not driver.enabled
    driver.close()  # idempotent: nothing more is sent
    assert len(_wait_log(peer, n_before + len(stop))) == n_before + len(stop)
    decoded = [Codec("g1").decode(can.Message(arbitration_id=a, data=d, is_extended_id=False))
               for a, d in peer.log if a >> 8 == 0]
    probes = [m for m in decoded if not isinstance(m, Command)]
    assert [m.data[0] for m in probes] == [91, 91]  # the generation probe GET_FIRMWARE_VERSION (G2 only)
    assert {m.name for m in decoded if isinstance(m, Command)} <= commands_sent("g1")
    bus.close()


def test_g2_bring_up_velocity_mode_and_stop(channel: str, peer_factory) -> None:
    peer = peer_factory(gen="g2")
    driver, bus = _driver(channel)
    info = driver.bring_up()
    assert {i.generation for i in info.values()} == {"g2"} and driver.mode == "velocity"
    expected = _expected_bring_up("g2")
    assert _wait_log(peer, len(expected)) == expected
    robot = RobotConfig()
    qdot = np.radians([10.0, -10.0, 0.0, 25.0])
    n0 = len(peer.log)
    driver.poll(1.0)
    assert driver.command(qdot, driver.feedback.q.copy(), now=1.0) == 4
    got = _wait_log(peer, n0 + 4)[n0:]
    for (_aid, data), j, v in zip(got, robot.joints, qdot, strict=True):
        ticks_s = j.sign * math.degrees(v) * j.encoder
        acc = max(1, round(j.encoder * 200.0 * 16 / 1e6))
        assert data == bytes([28 | (0x80 if j.channel else 0)]) + struct.pack("<hh", round(ticks_s * 16 / 1000), acc)
    n0 = len(peer.log)
    driver.close()
    stop = _expected_stop("g2")
    assert _wait_log(peer, n0 + len(stop))[n0:] == stop
    sent = {Codec("g2").decode(can.Message(arbitration_id=a, data=d, is_extended_id=False)).name
            for a, d in peer.log if a >> 8 == 0}
    assert sent <= commands_sent("g2")
    bus.close()


def test_feedback_velocity_status_pid_ages_and_rejections(channel: str, peer_factory) -> None:
    peer = peer_factory(gen="g1")
    driver, bus = _driver(channel)
    driver.bring_up()
    driver.poll(5.0)
    peer.broadcast(0x1B7, struct.pack("<hhhh", 13, -5, 1, 0))           # VELOCITY board 11, ticks/ms
    peer.broadcast(0x1C3, bytes([0x0F, 0, 0xD0, 0, 0x02, 0x07]))        # STATUS board 12 (G1: an event; byte 0
    #                                                                     axis 0's unmasked OR, bytes 2-5 stale)
    peer.broadcast(0x1B2, struct.pack("<hh", 1333, -17))                # PID_VAL board 11
    peer.broadcast(0x1B1, bytes(7))                                     # malformed POSITION
    peer.broadcast(0x00B, bytes([0x1B, 0, 0, 0, 0, 1, 0]))              # another master commanding board 11
    peer.broadcast(0x1C1, struct.pack("<ii", 40000, -200000))          # POSITION board 12
    for _ in range(200):
        fb = driver.poll(6.0)
        if fb.last_position[1] == 6.0 and fb.rejected:
            break
        threading.Event().wait(0.005)
    robot = RobotConfig()
    j0, j1 = robot.joints[0], robot.joints[1]
    assert fb.qdot[0] == pytest.approx(math.radians(13000 / j0.encoder * j0.sign))
    assert fb.qdot[1] == pytest.approx(math.radians(-5000 / j1.encoder * j1.sign))
    # G1's STATUS says only that board 12 reports something (and axis 0's register): its other bytes are not read
    assert list(fb.status_reports) == [0, 1] and list(fb.status_byte0) == [0, 0x0F] and fb.any_fault
    assert not fb.fault.any() and not fb.can_status.any() and not fb.board_status.any()
    assert list(fb.pid[:2]) == [1333, -17]
    assert fb.rejected == 1 and driver.codec.rejections() == {"WRONG_LENGTH": 1}
    assert fb.foreign_commands == 1
    fb = driver.poll(6.5)
    assert fb.position_age_s[1] == pytest.approx(0.5) and fb.age_s[0] == pytest.approx(0.5)
    driver.close()
    bus.close()


def test_non_finite_command_holds_the_joint(channel: str, peer_factory) -> None:
    peer = peer_factory(gen="g1")
    driver, bus = _driver(channel)
    driver.bring_up()
    driver.poll(1.0)
    n0 = len(peer.log)
    driver.command(np.array([np.nan, 0.0, 0.0, 0.0]), driver.feedback.q.copy(), now=1.0)
    _aid, data = _wait_log(peer, n0 + 1)[n0]
    assert driver.bad_commands == 1
    assert struct.unpack_from("<ih", data, 1) == (START_TICKS[11][0], 1)   # hold at the measured position
    driver.close()
    bus.close()


def test_silent_board_is_named(channel: str, peer_factory) -> None:
    peer_factory(gen="g1", silent=(12,))
    driver, bus = _driver(channel)
    with pytest.raises(BoardError, match=r"board 12 did not answer bootloader discovery"):
        driver.bring_up()
    assert not driver.enabled
    bus.close()


def test_g0_firmware_is_refused_before_anything_is_enabled(channel: str, peer_factory) -> None:
    peer = peer_factory(gen="g1", g0=True)
    driver, bus = _driver(channel)
    with pytest.raises(BoardError, match=r"board 11 runs G0 firmware"):
        driver.bring_up()
    assert _wait_log(peer, 1) == [(0x70B, b"\xff")]
    bus.close()


def test_read_back_mismatch_is_refused_and_nothing_enabled(channel: str, peer_factory) -> None:
    peer = peer_factory(gen="g1", ignore=(42,))   # the board drops SET_TLIM: TLIM stays 0 (no output)
    driver, bus = _driver(channel)
    with pytest.raises(BoardError, match=r"board 11 channel 0 \(q0\): GET_TLIM reads 0, 1333 was sent"):
        driver.bring_up()
    assert not any(d[0] & 0x7F in (1, 5) for a, d in peer.log if a >> 8 == 0)
    bus.close()


def test_format_error_after_configuration_is_refused(channel: str, peer_factory) -> None:
    peer_factory(gen="g1", vel_shift_len=3)   # a board that wants the len-3 SET_VEL_SHIFT
    driver, bus = _driver(channel)
    with pytest.raises(BoardError, match=r"board 11 channel 0 \(q0\) reports error FORMAT"):
        driver.bring_up()
    bus.close()


def test_velocity_mode_on_g1_is_refused(channel: str, peer_factory) -> None:
    peer_factory(gen="g1")
    driver, bus = _driver(channel, command_mode="velocity")
    with pytest.raises(BoardError, match="no velocity watchdog"):
        driver.bring_up()
    bus.close()


def test_configured_generation_must_match(channel: str, peer_factory) -> None:
    peer_factory(gen="g1")
    bus = CanBus(can.Bus(interface="virtual", channel=channel))
    robot = dataclasses.replace(RobotConfig(), firmware="g2")
    driver = BoardDriver(bus, robot, CanConfig(interface="virtual", channel=channel))
    with pytest.raises(BoardError, match=r"board 11 runs g1 firmware but robot.firmware = 'g2'"):
        driver.bring_up()
    bus.close()


def test_steps_out_of_order_are_refused() -> None:
    bus = CanBus(can.Bus(interface="virtual", channel="boards-order"))
    driver = BoardDriver(bus, RobotConfig(), CanConfig(interface="virtual", channel="boards-order"))
    with pytest.raises(BoardError, match="fingerprint"):
        driver.configure()
    assert driver.command(np.zeros(4), np.zeros(4), 0.0) == 0   # not enabled: nothing sent
    bus.close()


def test_probe_reports_without_enabling(channel: str, peer_factory, capsys) -> None:
    import io

    from jamesd.can import probe

    peer = peer_factory(gen="g1")
    out = io.StringIO()
    assert probe.main(["--can-interface", "virtual", "--can-channel", channel, "--seconds", "0.02"], out=out) == 0
    text = out.getvalue()
    assert "board 11: g1 firmware, type 2DC, VERSION 0x0112" in text and "board 12:" in text
    robot = RobotConfig()
    j3 = robot.joints[3]
    assert f"{j3.q_from_ticks(START_TICKS[12][1]):.2f}" in text.splitlines()[6]
    assert "OUTSIDE" not in text
    sent = [d[0] & 0x7F for a, d in _wait_log(peer, 1) if a >> 8 == 0]
    assert not {1, 5, 9} & set(sent)                       # never enabled
    assert sent[-2:] == [73, 73]                           # broadcast masks cleared on exit


def test_probe_names_a_silent_board(channel: str, peer_factory, capsys) -> None:
    from jamesd.can import probe

    peer_factory(gen="g1", silent=(11,))
    assert probe.main(["--can-interface", "virtual", "--can-channel", channel, "--seconds", "0"]) == 1
    assert "board 11 did not answer bootloader discovery" in capsys.readouterr().err


def test_replan_speed_factor() -> None:
    """r(τ) = (18 − 32τ + 15τ²)/(30(1 − τ)²) at the plan length t_f with T_look = r·t_f (docstring numbers)."""
    r10 = replan_speed_factor(0.010, 0.050)
    assert r10 == pytest.approx(0.6195, abs=2e-4)
    tau = 1.0 / 8.07  # t_f = 80.7 ms: T_look = r·t_f
    assert (18 - 32 * tau + 15 * tau * tau) / (30 * (1 - tau) ** 2) * 0.0807 == pytest.approx(0.050, abs=1e-4)
    assert replan_speed_factor(0.005, 0.05) < r10 < replan_speed_factor(0.020, 0.05) < 0.7
    assert replan_speed_factor(1e-5, 0.05) == pytest.approx(0.6, abs=1e-3)  # plans much longer than a period
    assert replan_speed_factor(0.020, 0.020) == pytest.approx(0.875)  # T_look < 1.46 periods: shortest steady plan
    for bad in ((0.0, 0.05), (0.01, -1.0), (math.nan, 0.05), (0.01, math.inf)):
        with pytest.raises(ValueError):
            replan_speed_factor(*bad)


def test_set_command_period_sets_the_speed_factor(channel: str, peer_factory) -> None:
    """The POSITION_MOVE speed field is r(period)·|qdot| in wire units (10 ticks/s), r from set_command_period."""
    peer = peer_factory()
    driver, bus = _driver(channel)
    driver.bring_up()
    q = driver.feedback.q.copy()  # the reference at the measured angle: the catch-up term equals |qdot|
    qdot = np.radians([10.0, 0.0, 0.0, 0.0])
    j0 = RobotConfig().joints[0]
    for period in (0.005, 0.020):
        driver.set_command_period(period)
        n_before = len(peer.log)
        assert driver.command(qdot, q, now=1.0) == 4
        aid, data = _wait_log(peer, n_before + 4)[n_before]
        assert aid == 0x00B and data[0] == 27
        want = replan_speed_factor(period, driver.lookahead_s) * 10.0 * j0.encoder / 10.0
        assert struct.unpack_from("<h", data, 5)[0] == round(want)
    with pytest.raises(ValueError):
        driver.set_command_period(0.0)
    driver.close()
    bus.close()


def test_lookahead_is_lengthened_to_a_steady_replan_at_long_periods(channel: str) -> None:
    driver, bus = _driver(channel, lookahead_s=0.02)
    driver.set_command_period(0.010)
    assert driver.lookahead_s == 0.02  # 2 periods: the configured value stands
    driver.set_command_period(0.020)
    assert driver.lookahead_s == pytest.approx(0.030)  # 1 period would not re-plan steadily: 1.5 periods
    assert 0.0 < replan_speed_factor(0.020, driver.lookahead_s) < 1.0
    with pytest.raises(ValueError):
        driver.set_command_period(0.0)
    bus.close()


# ---------------------------------------------------------------------------------------------------------------
# poll and command through the one codec: poll's feedback against a reference model of the documented rules on the
# codec's decoding (the decoder itself is checked against the golden vectors, test_vectors.py), and command's frames
# against the documented formulas and the codec's encoders; on golden vectors, Hypothesis input and a 7-joint arm.

ROBOT = RobotConfig()
VECTORS = Path(__file__).resolve().parents[1] / "firmware_proto" / "vectors"
_FEEDBACK_TYPES = (1, 2, 3, 7)  # POSITION PID_VAL STATUS VELOCITY
_FEEDBACK_IDS = [0x100 | b << 4 | t for b in ROBOT.boards for t in _FEEDBACK_TYPES]
_FB_ARRAYS = ("q", "qdot", "ticks", "pid", "fault", "mode", "last_rx", "last_position", "age_s", "position_age_s",
              "can_status", "board_status", "stalled", "status_reports", "status_byte0")
_FB_COUNTERS = ("frames", "rejected", "overflows", "foreign_commands", "implausible")


def _joint(name: str, board: int, channel: int, encoder: float, sign: int, offset: float) -> JointConfig:
    return JointConfig(name, board=board, channel=channel, encoder=encoder, zero=0.0, sign=sign, offset=offset,
                       q_min=-90.0, q_max=90.0, fw_min=-120.0, fw_max=120.0)


# a 7-joint arm on 4 boards: board 14 carries one joint, its channel 1 is not ours
ARM7 = dataclasses.replace(ROBOT, joints=(
    _joint("j0", 11, 0, 1261.52, -1, -30.0), _joint("j1", 11, 1, 2523.04, 1, 45.0),
    _joint("j2", 12, 0, 676.91, -1, 25.0), _joint("j3", 12, 1, 3358.72, -1, -10.0),
    _joint("j4", 13, 1, 1000.0, 1, 0.0), _joint("j5", 13, 0, 800.0, 1, 5.0), _joint("j6", 14, 0, 500.0, -1, 0.0)),
    position_source_boards=())


class _ListBus:
    """A bus stub: hands out queued frames; keeps (id, bytes) of every frame sent."""

    def __init__(self) -> None:
        self.rx: deque[can.Message] = deque()
        self.tx: list[tuple[int, bytes]] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.rx.popleft() if self.rx else None

    def send(self, msg: can.Message, timeout: float | None = None) -> bool:
        self.tx.append((msg.arbitration_id, bytes(msg.data)))
        return True


def _stub_driver(gen: str, robot: RobotConfig = ROBOT, **can_kw: object) -> BoardDriver:
    """A driver of generation ``gen`` on a stub bus, enabled (the stall watchdog runs)."""
    d = BoardDriver(_ListBus(), robot, CanConfig(**can_kw))  # type: ignore[arg-type]
    d._set_generation(gen)
    d.enabled = True
    return d


class _Model:
    """BoardState's documented rules (BoardState, POSITION_JUMP_DEG, the stall watchdog), written out per joint in
    plain Python on the codec's decoding: the reference for BoardDriver.poll."""

    def __init__(self, gen: str, robot: RobotConfig) -> None:
        self.robot = robot
        self.codec = Codec(gen, robot.pc_address, boards=robot.boards)
        self.per_s = self.codec.gen.velocity_broadcast_per_s
        n, nb = len(robot.joints), len(robot.boards)
        self.a = [j.sign * j.encoder * 180.0 / math.pi for j in robot.joints]
        self.b = [(j.offset + j.zero) * j.encoder for j in robot.joints]
        self.at = {(j.board, j.channel): i for i, j in enumerate(robot.joints)}
        self.fb = {"q": [0.0] * n, "qdot": [0.0] * n, "ticks": [0] * n, "pid": [0] * n, "fault": [0] * n,
                   "mode": [-1] * n, "last_rx": [-math.inf] * nb, "last_position": [-math.inf] * nb,
                   "age_s": [math.inf] * nb, "position_age_s": [math.inf] * nb, "can_status": [0] * nb,
                   "board_status": [0] * nb, "stalled": [False] * n, "status_reports": [0] * nb,
                   "status_byte0": [0] * nb}
        self.counters = dict.fromkeys(_FB_COUNTERS, 0)
        self.seen = [False] * n
        self.since: list[float | None] = [None] * n
        self.sat_ticks = [0] * n
        self.replies: dict[tuple[int, int], Reply] = {}

    def poll(self, frames: list[can.Message], now: float) -> None:
        fb, c = self.fb, self.counters
        boards = self.robot.boards
        for f in frames:
            m = self.codec.decode(f)
            if isinstance(m, Rejected):
                c["rejected"] += 1
                continue
            c["frames"] += 1
            if isinstance(m, Command | BootloaderRequest):
                c["foreign_commands"] += 1
                continue
            bi = boards.index(m[0]) if m[0] in boards else None
            if bi is not None:
                fb["last_rx"][bi] = now
            if isinstance(m, PositionBroadcast):
                ok = [self._position(m.board, ch, t) for ch, t in ((0, m.ticks0), (1, m.ticks1))]
                if bi is not None and all(ok):
                    fb["last_position"][bi] = now
            elif isinstance(m, VelocityBroadcast):
                for ch, v in ((0, m.speed0), (1, m.speed1)):
                    if (i := self.at.get((m.board, ch))) is not None:
                        fb["qdot"][i] = v * self.per_s / self.a[i]
            elif isinstance(m, StatusBroadcast) and self.codec.gen.status_event_only:  # G1: an event, byte 0
                if bi is not None:
                    fb["status_reports"][bi] += 1
                    fb["status_byte0"][bi] = m.fault0
            elif isinstance(m, StatusBroadcast):
                if bi is not None:
                    fb["can_status"][bi], fb["board_status"][bi] = m.can_status, m.board_status
                for ch, fault, mode in ((0, m.fault0, m.mode0), (1, m.fault1, m.mode1)):
                    if (i := self.at.get((m.board, ch))) is not None:
                        fb["fault"][i], fb["mode"][i] = fault, -1 if mode is None else mode
            elif isinstance(m, PidBroadcast):
                for ch, v in ((0, m.pid0), (1, m.pid1)):
                    if (i := self.at.get((m.board, ch))) is not None:
                        fb["pid"][i] = v
            elif isinstance(m, Reply):
                self.replies[(m.board, m.data0)] = m
            elif isinstance(m, RawBroadcast) and m.name == "OVERFLOW":
                c["overflows"] += 1
        fb["age_s"] = [now - t for t in fb["last_rx"]]
        fb["position_age_s"] = [now - t for t in fb["last_position"]]
        for i, j in enumerate(self.robot.joints):  # the stall watchdog
            if abs(fb["pid"][i]) < STALL_PWM_FRACTION * j.pid.tlim:
                self.since[i] = None
            elif self.since[i] is None or abs(fb["ticks"][i] - self.sat_ticks[i]) > STALL_DEG * j.encoder:
                self.since[i], self.sat_ticks[i] = now, fb["ticks"][i]
            elif now - self.since[i] >= STALL_S:
                fb["stalled"][i] = True

    def _position(self, board: int, ch: int, ticks: int) -> bool:
        i = self.at.get((board, ch))
        if i is None:
            return True
        if self.seen[i] and abs(ticks - self.fb["ticks"][i]) > POSITION_JUMP_DEG * self.robot.joints[i].encoder:
            self.counters["implausible"] += 1
            return False
        self.seen[i] = True
        self.fb["ticks"][i] = ticks
        self.fb["q"][i] = (ticks - self.b[i]) / self.a[i]
        return True

    def state(self) -> tuple[object, ...]:
        return self.fb, self.counters, self.codec.decoded, list(self.codec.rejected), self.replies


def _state(d: BoardDriver) -> tuple[object, ...]:
    fb = d.feedback
    return ({k: getattr(fb, k).tolist() for k in _FB_ARRAYS}, {k: getattr(fb, k) for k in _FB_COUNTERS},
            d.codec.decoded, list(d.codec.rejected), dict(d._replies))


def _poll_both(d: BoardDriver, model: _Model, frames: list[can.Message], now: float) -> None:
    d.bus.rx.extend(frames)  # type: ignore[attr-defined]
    assert d.poll(now) is d.feedback
    model.poll(frames, now)
    assert _state(d) == model.state()


@pytest.mark.parametrize("gen", ["g1", "g2"])
@pytest.mark.parametrize("log", sorted(VECTORS.glob("*.log")), ids=lambda p: p.stem)
def test_poll_takes_every_golden_vector_as_the_reference_model_does(gen: str, log: Path) -> None:
    frames = list(can.CanutilsLogReader(str(log)))
    d, model = _stub_driver(gen), _Model(gen, ROBOT)
    for k, f in enumerate(frames):  # frame by frame, then all of them in one poll
        _poll_both(d, model, [f], 1.0 + 0.01 * k)
    _poll_both(d, model, frames, 2.0)
    if log.stem == f"{gen}_broadcasts":  # the frames did reach the feedback
        assert d.feedback.frames >= len(frames) and np.isfinite(d.feedback.last_position).any()


def test_poll_takes_each_feedback_broadcast_into_the_state() -> None:
    """One broadcast of each feedback type per board, in wire units, lands in the joints of that board."""
    d = _stub_driver("g2")
    codec = d.codec
    frames = []
    for k, b in enumerate(ROBOT.boards):
        frames += [codec.encode_broadcast("POSITION", b, 1000 * (k + 1), -1000 * (k + 1)),
                   codec.encode_broadcast("VELOCITY", b, 3 + k, -2, 0, 0),
                   codec.encode_broadcast("PID_VAL", b, 120 + k, -80, 9, -6),
                   codec.encode_broadcast("STATUS", b, 0x08 if k else 0, 1, 0x10, 2, 0x02 * k, 0, 0, 0)]
    d.bus.rx.extend(frames)  # type: ignore[attr-defined]
    fb = d.poll(3.0)
    assert fb.ticks.tolist() == [1000, -1000, 2000, -2000] and fb.pid.tolist() == [120, -80, 121, -80]
    j = ROBOT.joints
    assert fb.q.tolist() == pytest.approx([math.radians(jj.q_from_ticks(t)) for jj, t in zip(j, fb.ticks, strict=True)])
    assert fb.qdot[2] == pytest.approx(math.radians(4000 / j[2].encoder * j[2].sign))
    assert fb.fault.tolist() == [0, 0x10, 0x08, 0x10] and fb.mode.tolist() == [1, 2, 1, 2]
    assert fb.can_status.tolist() == [0, 0x02] and fb.last_position.tolist() == [3.0, 3.0]
    assert fb.frames == len(frames) and fb.rejected == 0 and d.codec.decoded == len(frames)


@st.composite
def _frames(draw: st.DrawFn, robot: RobotConfig = ROBOT) -> can.Message:
    """Mostly well-formed feedback broadcasts of the boards (ticks around a base: some jumps are implausible, PID
    around the stall threshold), the rest any frame: any identifier, length and flags."""
    ids = [0x100 | b << 4 | t for b in robot.boards for t in _FEEDBACK_TYPES]
    if draw(st.integers(0, 3)):
        aid = draw(st.sampled_from(ids))
        t = aid & 0xF
        if t == 1:
            data = struct.pack("<ii", *(50000 * (k + 1) + draw(st.integers(-3000, 3000)) for k in (0, 1)))
        elif t == 2:
            n = draw(st.sampled_from((2, 4)))  # G1 pid0 pid1, G2 also the duty cycles (the other gives a reject)
            data = struct.pack("<" + "h" * n, *draw(st.lists(st.integers(-1400, 1400), min_size=n, max_size=n)))
        elif t == 3:
            data = draw(st.binary(min_size=6, max_size=8))
        else:
            data = struct.pack("<hhhh", *draw(st.lists(st.integers(-0x8000, 0x7FFF), min_size=4, max_size=4)))
        return can.Message(arbitration_id=aid, data=data, is_extended_id=False)
    aid = draw(st.sampled_from(ids) | st.integers(0, 0x7FF))
    return can.Message(arbitration_id=aid, data=draw(st.binary(max_size=8)), is_extended_id=draw(st.booleans()),
                       is_remote_frame=draw(st.booleans()), is_error_frame=draw(st.booleans()), check=False)


@settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(gen=st.sampled_from(("g1", "g2")), robot=st.sampled_from((ROBOT, ARM7)), data=st.data())
def test_poll_on_any_frames_matches_the_reference_model(gen: str, robot: RobotConfig, data: st.DataObject) -> None:
    ticks = data.draw(st.lists(st.tuples(st.lists(_frames(robot), max_size=8), st.floats(0.0, 0.08)), min_size=1,
                               max_size=12))
    d, model = _stub_driver(gen, robot), _Model(gen, robot)
    now = 1.0
    for frames, dt in ticks:
        now += dt
        _poll_both(d, model, frames, now)


def _reference_frames(d: BoardDriver, qdot: list[float], q: list[float], qd_max: float,
                      period: float) -> tuple[list[tuple[int, bytes]], int]:
    """What command() must send, from its documented formulas and the codec's encoders; and the number of
    non-finite joints."""
    look = d.lookahead_s
    gain = replan_speed_factor(period, look)
    robot = d.robot
    frames, bad = [], 0
    moves = []  # position mode: (target, speed before the cap, the cap) per joint, ticks and ticks/s
    for i, j in enumerate(robot.joints):
        a, b = j.sign * j.encoder * 180.0 / math.pi, (j.offset + j.zero) * j.encoder
        measured = int(d.feedback.ticks[i])
        qi, vi = q[i], qdot[i]
        if not (math.isfinite(q[i]) and math.isfinite(qdot[i])):
            qi, vi = (measured - b) / a, 0.0
        lo, hi = _limits(robot)[i]
        target = min(max(a * (qi + vi * look) + b, lo), hi)
        moves.append((target, max(abs(vi * a), abs(target - measured) / look), abs(qd_max * a)))
    # the speed cap scales every joint's speed by the same factor (the direction kept, issue 14)
    scale = min([1.0] + [cap / speed for _, speed, cap in moves if speed > cap])
    for i, j in enumerate(robot.joints):
        a, b = j.sign * j.encoder * 180.0 / math.pi, (j.offset + j.zero) * j.encoder
        measured = int(d.feedback.ticks[i])
        qi, vi = q[i], qdot[i]
        if not (math.isfinite(qi) and math.isfinite(vi)):
            bad += 1
            qi, vi = (measured - b) / a, 0.0
        if d.mode == "position":
            target, speed, _ = moves[i]
            speed = speed * scale if scale < 1.0 else speed
            creep = abs(vi) / math.radians(CREEP_SPEED_DEG_S)
            speed *= gain if creep >= 1.0 else gain + (1.0 - gain) * (1.0 - creep)
            msg = d.codec.position_move(j.board, j.channel, target, d.codec.position_move_speed(speed))
        else:
            accel = d.codec.velocity_move_accel(j.encoder * d.cfg.accel_deg_s2, robot.vel_shift)
            msg = d.codec.velocity_move(j.board, j.channel, d.codec.velocity_move_velocity(vi * a, robot.vel_shift),
                                        accel)
        frames.append((msg.arbitration_id, bytes(msg.data)))
    return frames, bad


_JOINT_VALUE = st.one_of(st.floats(-3.0, 3.0), st.floats(-1e6, 1e6), st.floats(allow_nan=True, allow_infinity=True))


@settings(max_examples=400, deadline=None, database=None)
@given(mode=st.sampled_from((("g1", "position"), ("g2", "position"), ("g2", "velocity"))),
       robot=st.sampled_from((ROBOT, ARM7)), data=st.data(), qd_max=st.floats(0.01, 10.0),
       period=st.floats(0.002, 0.05))
def test_command_frames_follow_the_documented_formulas(mode: tuple[str, str], robot: RobotConfig,
                                                       data: st.DataObject, qd_max: float, period: float) -> None:
    n = len(robot.joints)
    q = data.draw(st.lists(_JOINT_VALUE, min_size=n, max_size=n))
    qdot = data.draw(st.lists(_JOINT_VALUE, min_size=n, max_size=n))
    ticks = data.draw(st.lists(st.integers(-400000, 400000), min_size=2 * len(robot.boards),
                               max_size=2 * len(robot.boards)))
    gen, command_mode = mode
    d = _stub_driver(gen, robot, command_mode=command_mode)
    d.set_speed_limit(qd_max)
    d.set_command_period(period)
    d.bus.rx.extend(d.codec.encode_broadcast("POSITION", b, ticks[2 * k], ticks[2 * k + 1])  # type: ignore[attr-defined]
                    for k, b in enumerate(robot.boards))
    d.poll(0.5)
    want, bad = _reference_frames(d, qdot, q, qd_max, period)
    for _ in range(2):  # the same inputs give the same frames again
        d.bus.tx.clear()  # type: ignore[attr-defined]
        assert d.command(np.array(qdot), np.array(q), now=1.0) == n
        assert d.bus.tx == want  # type: ignore[attr-defined]
    assert d.bad_commands == 2 * bad


def test_a_seven_joint_arm_on_four_boards() -> None:
    """Joints on any (board, channel): board 14's channel 1 is not ours, so its reading, fault and PID are ignored,
    nothing is sent to it, and each joint's frame carries its own board and axis bit."""
    d = _stub_driver("g1", ARM7)
    assert d.boards == (11, 12, 13, 14)
    codec = d.codec
    d.bus.rx.extend([codec.encode_broadcast("POSITION", b, 1000 * b, -1000 * b)  # type: ignore[attr-defined]
                     for b in d.boards])
    d.bus.rx.extend([codec.encode_broadcast("STATUS", 14, 0, 0, 0x08, 0, 0, 0),  # type: ignore[attr-defined]
                     codec.encode_broadcast("PID_VAL", 14, 7, 1333)])
    fb = d.poll(1.0)
    assert fb.ticks.tolist() == [11000, -11000, 12000, -12000, -13000, 13000, 14000]
    assert not fb.fault.any() and fb.pid.tolist() == [0] * 6 + [7]  # the other axis of board 14 is not ours
    assert fb.last_position.tolist() == [1.0] * 4 and fb.have_positions
    mid = np.radians([(j.q_min + j.q_max) / 2 for j in ARM7.joints])
    assert d.command(np.zeros(7), mid, now=1.0) == 7
    sent = [(aid, data[0]) for aid, data in d.bus.tx]  # type: ignore[attr-defined]
    assert sent == [(0x00B, 27), (0x00B, 27 | 0x80), (0x00C, 27), (0x00C, 27 | 0x80), (0x00D, 27 | 0x80),
                    (0x00D, 27), (0x00E, 27)]
    g2 = _stub_driver("g2", ARM7)
    assert g2.mode == "velocity" and g2.command(np.full(7, 0.1), mid, now=1.0) == 7
    assert [aid for aid, _ in g2.bus.tx] == [0x00B, 0x00B, 0x00C, 0x00C, 0x00D, 0x00D, 0x00E]  # type: ignore[attr-defined]


def test_command_frames_are_recorded_and_delivered_as_sent(tmp_path: Path, channel: str) -> None:
    rec = tmp_path / "cmd.log"
    peer = can.Bus(interface="virtual", channel=channel)
    log = CanLog(rec, channel)
    bus = CanBus(can.Bus(interface="virtual", channel=channel), log=log)
    d = BoardDriver(bus, ROBOT, CanConfig())
    d._set_generation("g1")
    d.enabled = True
    mid = np.radians([(j.q_min + j.q_max) / 2 for j in ROBOT.joints])
    sent = []
    for k, q in enumerate((mid, mid + 0.1)):
        ref = _stub_driver("g1")
        assert d.command(np.full(4, 0.05), q, now=1.0 + k) == 4
        ref.command(np.full(4, 0.05), q, now=1.0 + k)
        sent += ref.bus.tx  # type: ignore[attr-defined]
    bus.close()
    log.close()
    got = []
    while (m := peer.recv(0.0)) is not None:
        got.append((m.arbitration_id, bytes(m.data)))
    peer.shutdown()
    logged = [(f.arbitration_id, bytes(f.data)) for f in can.CanutilsLogReader(str(rec))]
    assert got == logged == sent and len(sent) == 8 and sent[:4] != sent[4:]


def test_can_codec_benchmark_runs_and_reports_its_rows(tmp_path: Path) -> None:
    """benchmarks/can_codec.py in a tiny configuration (a smoke test, not a timing test)."""
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "c.json"
    r = subprocess.run([sys.executable, str(root / "benchmarks" / "can_codec.py"), "--reps", "50", "--json",
                        str(out)], capture_output=True, text=True, timeout=120, check=False, cwd=root)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(out.read_text())["results"]["results_us"]
    for gen, mode in (("g1", "position"), ("g2", "velocity")):
        assert res[gen]["_frames"] == {"per poll": 12, "command mode": mode}
        for row in ("poll", "command", "poll + command"):
            s = res[gen][row]
            assert s["n"] == 50 and 0.0 < s["median"] <= s["p99"] <= s["max"], (gen, row)


def test_the_speed_cap_scales_every_joint_together() -> None:
    """One joint above the cap of set_speed_limit: every joint's POSITION_MOVE speed shrinks by the same factor,
    so that the joints keep moving in proportion (the direction kept, issue 14); below the cap nothing changes."""
    d = _stub_driver("g1", ROBOT)
    d.set_speed_limit(math.radians(25.0))
    caps = list(d._speed_cap)
    speeds = [2.0 * caps[0], 0.5 * caps[1], 0.1 * caps[2], 0.0]
    got = d._cap_speeds(speeds)
    assert got[0] == pytest.approx(caps[0], rel=1e-12)
    for g, s in zip(got, speeds, strict=True):
        assert g == pytest.approx(0.5 * s, rel=1e-12)
    below = [0.9 * c for c in caps]
    assert d._cap_speeds(below) == below
