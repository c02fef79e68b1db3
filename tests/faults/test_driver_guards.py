"""The driver's two feedback guards added for the fault matrix, frame by frame (no emulator, no clock): the
implausible-jump filter on POSITION readings and the stall watchdog. The end-to-end tests that motivated them
are test_link_faults.py (corrupted frames) and test_bus_faults.py (stuck encoder)."""

from __future__ import annotations

import can
import pytest

from jamesd.can.boards import POSITION_JUMP_DEG, STALL_PWM_FRACTION, STALL_S, BoardDriver
from jamesd.config import CanConfig, RobotConfig

ROBOT = RobotConfig()
J0 = ROBOT.joints[0]  # board 11 channel 0


class _Bus:
    def __init__(self) -> None:
        self.rx: list[can.Message] = []
        self.tx: list[can.Message] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.rx.pop(0) if self.rx else None

    def send(self, msg: can.Message, timeout: float | None = None) -> bool:
        self.tx.append(msg)
        return True


@pytest.fixture
def drv() -> tuple[BoardDriver, _Bus]:
    bus = _Bus()
    d = BoardDriver(bus, ROBOT, CanConfig())  # type: ignore[arg-type]
    return d, bus


def _position(d: BoardDriver, ticks0: int, ticks1: int = 0) -> can.Message:
    return d.codec.encode_broadcast("POSITION", J0.board, ticks0, ticks1)


def _pid(d: BoardDriver, pid0: int) -> can.Message:
    return d.codec.encode_broadcast("PID_VAL", J0.board, pid0, 0, 0, 0)


def test_a_position_jump_beyond_the_bound_is_rejected_counted_and_not_fresh(drv: tuple[BoardDriver, _Bus]) -> None:
    d, bus = drv
    base = 10_000
    bus.rx = [_position(d, base)]
    fb = d.poll(1.0)
    assert fb.ticks[0] == base and fb.last_position[0] == 1.0
    jump = int(POSITION_JUMP_DEG * J0.encoder) + 300  # one corrupted byte above the lowest moves ≥ 256 ticks more
    bus.rx = [_position(d, base + jump)]
    fb = d.poll(2.0)
    assert fb.ticks[0] == base and fb.implausible == 1
    assert fb.last_position[0] == 1.0  # not refreshed: a persisting bad reading ends in the staleness fault
    small = int(0.5 * POSITION_JUMP_DEG * J0.encoder)
    bus.rx = [_position(d, base + small)]
    fb = d.poll(3.0)
    assert fb.ticks[0] == base + small and fb.last_position[0] == 3.0


def test_the_stall_watchdog_fires_on_saturated_pwm_without_motion_only(drv: tuple[BoardDriver, _Bus]) -> None:
    d, bus = drv
    d.enabled = True  # as after enable(); the watchdog only runs while the boards are driven
    sat = int(STALL_PWM_FRACTION * J0.pid.tlim) + 1
    t = 0.0
    bus.rx = [_position(d, 5000), _pid(d, sat)]
    d.poll(t)
    moving = 5000
    while t < 3 * STALL_S:  # saturated but moving 1 deg every 10 ms: healthy (a heavy joint accelerating)
        t += 0.01
        moving += int(J0.encoder)
        bus.rx = [_position(d, moving), _pid(d, -sat)]
        assert not d.poll(t).stalled.any()
    while t < 6 * STALL_S:  # moving nothing at 60 % PWM: holding against gravity, healthy
        t += 0.01
        bus.rx = [_position(d, moving), _pid(d, int(0.6 * J0.pid.tlim))]
        assert not d.poll(t).stalled.any()
    t0 = t
    while not d.feedback.stalled[0]:  # saturated and not moving: a stall after STALL_S
        t += 0.01
        bus.rx = [_position(d, moving), _pid(d, sat)]
        d.poll(t)
        assert t - t0 < STALL_S + 0.05
    assert t - t0 >= STALL_S - 1e-9
    assert d.feedback.stalled.tolist() == [True, False, False, False]


def test_stop_idles_a_stalled_joint_before_the_zero_velocity_settle(drv: tuple[BoardDriver, _Bus]) -> None:
    d, bus = drv
    d.generation = "g1"
    d.codec = type(d.codec)("g1", ROBOT.pc_address, boards=ROBOT.boards)
    d.enabled = True
    d.feedback.stalled[0] = True
    d.cfg = CanConfig(stop_settle_s=0.0)
    d.stop()
    codes = [(m.arbitration_id & 0xF, m.data[0]) for m in bus.tx]
    idle = d.codec.gen.command("CONTROLLER_IDLE").code
    vel = d.codec.gen.command("VELOCITY_MOVE").code
    first_idle = codes.index((J0.board, idle | (0x80 if J0.channel else 0)))
    first_vel = next(i for i, (_b, c) in enumerate(codes) if c & 0x7F == vel)
    assert first_idle < first_vel
