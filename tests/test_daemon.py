"""The daemon in-process on the virtual bus: an internal error in the tick stops the arm like a fault; the tick's
feedback screen, q_ref advance and state fill against their reference formulations."""

from __future__ import annotations

import dataclasses
import math
import types
from collections import Counter

import numpy as np
import pytest

from jamesd.can.boards import Feedback
from jamesd.config import Config, ZenohConfig
from jamesd.daemon import BOARD_OVER_TEMPERATURE, CAN_BUS_OFF, EXIT_FAULT, Daemon, Mode, RunOptions
from jamesd.messages import StateEncoder, decode_state
from tests.e2e_helpers import weights_args
from tests.zenoh_helpers import endpoint, free_port


@pytest.fixture
def cfg() -> Config:
    c = Config()
    w = weights_args()
    planner = dataclasses.replace(c.planner, weights=w[1]) if w else c.planner
    return dataclasses.replace(c, zenoh=ZenohConfig(listen=(endpoint(free_port()),)), planner=planner,
                               loop=dataclasses.replace(c.loop, realtime=False, status_interval_s=0.0))


def test_internal_error_in_the_tick_stops_the_arm_and_exits_3(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    d = Daemon(cfg, RunOptions(virtual=True, duration_s=5.0, fault_linger_s=0.2))
    calls = {"n": 0}

    def broken_fk_jac(q):  # the kinematics fails after a second of healthy ticks
        calls["n"] += 1
        if calls["n"] > 100:
            raise RuntimeError("simulated bug")
        return real(q)

    try:
        d.configure()
        d.activate()
        real = d.kin.fk_jac_floats  # the tick's kinematics call
        monkeypatch.setattr(d.kin, "fk_jac_floats", broken_fk_jac)
        d._loop()
        assert d.mode == Mode.FAULT
        assert d.exit_status == EXIT_FAULT
        assert any("internal error: RuntimeError: simulated bug" in f for f in d.faults)
        assert not d.driver.enabled  # stopped: zero velocity, idle, PWM off
        assert d.clock.stats.count < 200  # it did not run to the duration
    finally:
        d.shutdown()
    assert d.mode == Mode.FINALIZED


def _feedback(rng: np.random.Generator) -> Feedback:
    fb = Feedback(4, (11, 12))
    fb.q[:] = rng.uniform(-1.0, 1.0, 4)
    fb.qdot[:] = rng.uniform(-0.5, 0.5, 4)
    fb.position_age_s[:] = rng.uniform(0.0, 0.01, 2)
    return fb


def test_feedback_screen_gives_exactly_the_full_watchdog_verdict() -> None:
    """The tick's list-based screen returns what the per-watchdog chain returns (message included) for healthy
    feedback and for every kind of bad one, alone or combined, including values that only look non-finite to a sum."""
    d = Daemon(Config())
    d.feedback_timeout_s = 0.05
    rng = np.random.default_rng(5)
    kinds = Counter()
    for k in range(4000):
        fb = _feedback(rng)
        for _ in range(int(rng.integers(0, 3)) if k % 2 else 0):
            what = int(rng.integers(9))
            i, b = int(rng.integers(4)), int(rng.integers(2))
            if what == 0:
                fb.position_age_s[b] = rng.choice([0.06, math.inf, math.nan, 0.05])
            elif what == 1:
                fb.fault[i] = rng.choice([0x01, 0x08, 0x40, 0x80])
            elif what == 2:
                fb.stalled[i] = True
            elif what == 3:
                fb.can_status[b] = rng.choice([0x01, CAN_BUS_OFF, 0x04])  # only bus-off is a fault
            elif what == 4:
                fb.board_status[b] = rng.choice([0x01, BOARD_OVER_TEMPERATURE])
            elif what == 5:
                fb.q[i] = rng.choice([math.nan, math.inf, -math.inf])
            elif what == 6:
                fb.qdot[i] = rng.choice([math.nan, math.inf, -math.inf])
            elif what == 7:  # finite, but the screen's sum overflows: no fault
                fb.q[:2] = 1e308
            else:
                fb.qdot[i], fb.qdot[(i + 1) % 4] = math.inf, -math.inf  # the sum is NaN
        full = d._feedback_fault(fb)
        assert d._check_feedback(fb, 0.0) == full
        assert d._check_feedback(fb, 0.0, fb.q.tolist(), fb.qdot.tolist()) == full
        kinds[full.split(":")[0] if full else None] += 1
    assert kinds[None] > 1000 and len(kinds) >= 8  # healthy ticks and every watchdog were exercised
    fb = _feedback(rng)
    fb.can_status[:] = 0x01  # an error-passive flag is no fault
    fb.q[:2] = 1e308
    assert d._check_feedback(fb, 0.0) is None
    fb.fault[2] = 0x08
    assert d._check_feedback(fb, 0.0) == "board 12 axis 0 (q2): fault overcurrent"


def test_q_ref_advance_is_the_clipped_integration() -> None:
    """q_ref += qdot·dt, clipped to q ± the reference band, then to the joint limits (np.clip twice), exactly."""
    d = Daemon(Config())
    q_min, q_max = np.radians(d.cfg.robot.q_min), np.radians(d.cfg.robot.q_max)
    d._q_min_l, d._q_max_l = q_min.tolist(), q_max.tolist()
    d._ref_band = math.radians(d.cfg.loop.reference_band_deg)
    rng = np.random.default_rng(6)
    ref = rng.uniform(q_min, q_max)
    d._q_ref, d._q_ref_l = ref.copy(), ref.tolist()  # as activate() sets them up
    d._q_ref_mv = memoryview(d._q_ref)
    for _ in range(2000):
        q = np.clip(ref + rng.normal(0.0, 0.01, 4), q_min - 0.02, q_max + 0.02)
        qdot = rng.normal(0.0, 0.4, 4)
        dt = float(rng.choice([0.005, 0.01, 0.02]))
        ref = np.clip(np.clip(ref + qdot * dt, q - d._ref_band, q + d._ref_band), q_min, q_max)
        d._advance_q_ref(qdot.tolist(), q.tolist(), dt)
        np.testing.assert_array_equal(d._q_ref, ref)
        assert d._q_ref_l == ref.tolist()


def test_state_fill_converts_at_the_edge_and_packs_to_a_valid_state() -> None:
    """The state message of a tick: degrees for the joints, the reference, the target and its error, the previous
    tick's phases; it packs to a payload decode_state accepts."""
    d = Daemon(Config())
    d.zio = types.SimpleNamespace(target=types.SimpleNamespace(valid=True, p_floats=(0.2, -0.1, 0.05), seq=7,
                                                                rejected=2, accepted=5))
    d.mode, d._saturated, d._qd_cmd_l = Mode.ACTIVE, True, [0.1, -0.2, 0.0, 0.3]
    d.clock.start()
    d.clock.wait()
    for p in range(5):
        d.clock.mark(p)
    d.clock.end_tick()
    enc = StateEncoder()
    q, qd, x = [0.1, 0.2, -0.3, 0.4], [0.01, 0.0, -0.02, 0.03], [0.21, -0.12, 0.04]
    d._fill_state(enc.msg, q, qd, x, (0.2, -0.11, 0.045), (0.01, 0.0, -0.01))
    st = decode_state(enc.pack())
    assert st["q"] == [math.degrees(v) for v in q] and st["qd"] == [math.degrees(v) for v in qd]
    assert st["qd_cmd"] == [math.degrees(v) for v in d._qd_cmd_l]
    assert st["x"] == x and st["x_ref"] == [0.2, -0.11, 0.045] and st["xd_ref"] == [0.01, 0.0, -0.01]
    assert st["target"] == [0.2, -0.1, 0.05] and st["target_seq"] == 7
    assert st["err"] == pytest.approx(math.dist((0.2, -0.1, 0.05), x), rel=1e-15)
    assert st["phase_us"] == d.clock.last_phase_us == d.clock.stats.phase_us[0].tolist()
    assert st["mode"] == "active" and st["saturated"] is True and st["rejected"] == 2 and st["targets"] == 5
    assert 0.0 < st["t"] < 1.0  # read from the clock
    d._fill_state(enc.msg, q, qd, None, None, None, 12.5)  # a fault tick: no hand, no reference; t given
    st = decode_state(enc.pack())
    assert st["xd_ref"] == [0.0, 0.0, 0.0] and st["x"] == x  # the last known hand stays
    assert st["t"] == 12.5
