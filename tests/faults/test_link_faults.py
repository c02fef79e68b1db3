"""Faults of the boards and the CAN link, end to end: `jamesd --virtual --emulator-faults ...` as a subprocess
following a moving target; the fault starts mid-motion (emulator time 4 s, the daemon is active after ≈1.5 s).
Each test asserts the documented reaction (docs/safety.md, fault matrix) and the safety envelope."""

from __future__ import annotations

import numpy as np
import pytest

from tests.e2e_helpers import CONTROLLER_IDLE, DISABLE_PWM_PAD, POSITION_MOVE, commands_to
from tests.faults.conftest import (
    JOINTS,
    QD_MAX,
    Outcome,
    assert_commands_safe,
    assert_safe,
    assert_wire_safe,
    joint_track,
    run_scenario,
)

ONSET = 4.0  # emulator seconds


def _stopped_after_fault(out: Outcome) -> None:
    """Fault reaction: exit 3, the fault published, zero command from the fault on, every joint idled and its
    PWM disabled, and no POSITION_MOVE after the idle."""
    assert out.rc == 3, out.stderr[-2000:]
    states = out.states
    k = next(i for i, s in enumerate(states) if s["mode"] == "fault")
    assert all(s["qd_cmd"] == [0.0] * 4 for s in states[k:])
    assert any(s["mode"] == "fault" for s in out.live), "the fault state was not published"
    frames = out.frames
    for j in JOINTS:
        cmds = [(code, t) for code, axis, _d, t in commands_to(frames, j.board) if axis == j.channel]
        codes = [c for c, _t in cmds]
        assert CONTROLLER_IDLE in codes and DISABLE_PWM_PAD in codes, j.name
        t_idle = min(t for c, t in cmds if c == CONTROLLER_IDLE)
        assert not any(c == POSITION_MOVE and t > t_idle for c, t in cmds), j.name


def _followed(out: Outcome) -> None:
    """Rode through: exit 0 after SIGTERM, no fault, and the arm kept following the target after the onset."""
    assert out.rc == 0, out.stderr[-2000:]
    states = out.states
    assert all(s["mode"] == "active" and not s["faults"] for s in states)
    moving = [s for s in states if s["target"] is not None]
    assert len(moving) > 300
    tail = moving[-200:]  # the last 2 s, well after the onset
    assert max(np.abs(s["qd_cmd"]).max() for s in tail) > 1.0  # still commanding motion
    assert np.ptp(np.array([s["x"] for s in tail]), axis=0).max() > 0.01  # the hand still moves with the target


@pytest.fixture(scope="module")
def silent(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    return run_scenario(tmp_path_factory.mktemp("silent"), f"silent=12@{ONSET}", seconds=12.0, expect_fault=True)


def test_silent_board_stops_the_arm_names_the_board_and_exits_3(silent: Outcome) -> None:
    _stopped_after_fault(silent)
    assert any("board 12" in f and "no position feedback" in f for f in silent.faults())
    assert_safe(silent)


@pytest.fixture(scope="module")
def loss(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    tmp = tmp_path_factory.mktemp("loss")
    conf = tmp / "lossy.toml"
    conf.write_text("[safety]\nfeedback_timeout_periods = 10\n")
    return run_scenario(tmp, f"drop=0.1@{ONSET}", seconds=7.0, args=("--config", str(conf)))


def test_10_percent_frame_loss_is_ridden_through_with_a_50ms_staleness_limit(loss: Outcome) -> None:
    """10 % of the frames in both directions lost from 4 s on; with safety.feedback_timeout_periods = 10 (50 ms)
    the daemon keeps following (3 consecutive losses are common at 10 %: 15 ms, the default, trips; 10 are not)."""
    _followed(loss)
    assert_safe(loss)
    frames = loss.frames
    for j in JOINTS:  # the loss is really there: POSITION broadcasts missing after the onset
        t, _q = joint_track(frames, j)
        gaps = np.diff(t[t > t[0] + ONSET])
        assert (gaps > 0.0075).mean() > 0.03, j.name


@pytest.fixture(scope="module")
def delay(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    return run_scenario(tmp_path_factory.mktemp("delay"), f"delay_ms=10@{ONSET}", seconds=7.0)


def test_delayed_frames_are_ridden_through(delay: Outcome) -> None:
    """Every board frame 10 ms late (one period) from 4 s on: fresh frames still arrive every 5 ms, so the
    staleness watchdog (receipt age) does not fire; the loop keeps following within the envelope."""
    _followed(delay)
    assert_safe(delay)


@pytest.fixture(scope="module")
def corrupt(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    return run_scenario(tmp_path_factory.mktemp("corrupt"), f"corrupt=0.01@{ONSET}", seconds=7.0)


def _median5(q: np.ndarray) -> np.ndarray:
    """Sliding median of 5 samples: the true track through isolated corrupted readings."""
    pad = np.pad(q, 2, mode="edge")
    return np.median(np.lib.stride_tricks.sliding_window_view(pad, 5), axis=1)


def test_corrupted_position_readings_never_reach_the_loop(corrupt: Outcome) -> None:
    """1 % of the board frames get one payload byte altered: implausible POSITION readings (a jump > 2°) are
    rejected by the driver, so the state stream's joint angles never jump; a corrupted STATUS byte that shows a
    fault bit stops the arm (the safe side) with a STATUS-named fault."""
    states = corrupt.states
    assert_commands_safe(states)
    q = np.array([s["q"] for s in states])
    step = np.abs(np.diff(q, axis=0)).max(axis=0)
    assert (step < 2.0).all(), f"joint angle steps between ticks {step}"
    frames = corrupt.frames
    assert_wire_safe(frames)
    injected = 0
    for j in JOINTS:
        t, qj = joint_track(frames, j)
        true = _median5(qj)
        injected += int((np.abs(qj - true) > 2.0).sum())
        assert true.min() >= j.q_min - 0.5 and true.max() <= j.q_max + 0.5, j.name
        k = np.searchsorted(t, t + 0.1)
        ok = k < len(t)
        speed = np.abs(true[k[ok]] - true[ok]) / (t[k[ok]] - t[ok])
        assert speed.max() <= 1.15 * QD_MAX, f"{j.name}: {speed.max():.1f} deg/s"
    assert injected > 5, "no corrupted POSITION reading in the CAN log: the fault was not injected"
    if corrupt.rc == 3:
        assert all(("fault" in f and "axis" in f) or "bus-off" in f or "over-temperature" in f
                   for f in corrupt.faults()), corrupt.faults()
    else:
        assert corrupt.rc == 0 and not corrupt.faults()


@pytest.fixture(scope="module")
def busoff(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    return run_scenario(tmp_path_factory.mktemp("busoff"), f"fault=11:busoff@{ONSET}", seconds=12.0,
                        expect_fault=True)


def test_bus_off_stops_the_arm_and_exits_3(busoff: Outcome) -> None:
    _stopped_after_fault(busoff)
    assert any("board 11" in f and "bus-off" in f for f in busoff.faults())
    assert_safe(busoff)


@pytest.fixture(scope="module")
def overcurrent(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    return run_scenario(tmp_path_factory.mktemp("overcurrent"), f"fault=12:1:overcurrent@{ONSET}", seconds=12.0,
                        expect_fault=True)


def test_overcurrent_bit_stops_the_arm_names_the_axis_and_exits_3(overcurrent: Outcome) -> None:
    _stopped_after_fault(overcurrent)
    assert any("board 12 axis 1" in f and "overcurrent" in f for f in overcurrent.faults())
    assert_safe(overcurrent)
