"""The pure Controller: one update per tick, deterministic, the joint bounds always applied, honest outputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from jamesd.compose import build_controller, load_weights
from jamesd.config import Config
from jamesd.control.controller import Controller, ControlMode, Result, TickInput

CFG = Config()
DT = CFG.loop.period_ms * 1e-3
HOLD_S = 0.02


@pytest.fixture(scope="module")
def net():
    return load_weights(CFG)


def _controller(net) -> Controller:
    return build_controller(CFG, net, HOLD_S, timed=False)


def _run(ctl: Controller, q0: np.ndarray, target, ticks: int, mode: ControlMode = ControlMode.ACTIVE) -> tuple:
    """An ideal plant: the joints move exactly at the commanded velocity. Returns (q, outputs as copies)."""
    q = q0.copy()
    outs = []
    for _ in range(ticks):
        out = ctl.update(TickInput(q=q.copy(), qd=np.zeros_like(q), target=None if target is None
                                   else np.asarray(target, dtype=float), dt=DT, mode=mode))
        outs.append((out.result, out.qd_cmd.copy(), out.q_cmd.copy(), out.x.copy(), out.x_ref.copy(),
                     out.reachable))
        q = q + out.qd_cmd * DT
    return q, outs


def test_holding_without_a_target(net) -> None:
    ctl = _controller(net)
    q0 = np.radians(CFG.robot.start_q_deg)
    ctl.reset(q0)
    out = ctl.update(TickInput(q=q0, qd=np.zeros(4), target=None, dt=DT, mode=ControlMode.ACTIVE))
    assert out.result == Result.HOLDING and not out.qd_cmd.any()
    np.testing.assert_array_equal(out.q_cmd, q0)
    np.testing.assert_allclose(out.x_ref, out.x, atol=1e-12)
    assert out.reachable is None and out.fault is None


def test_following_integrates_the_joint_reference_within_the_band_and_the_limits(net) -> None:
    ctl = _controller(net)
    q0 = np.radians(CFG.robot.start_q_deg)
    ctl.reset(q0)
    band = math.radians(CFG.loop.reference_band_deg)
    target = ctl.kin.fk(q0 + np.radians([20.0, 10.0, -10.0, -20.0]))
    q_ref = q0.copy()
    q = q0.copy()
    for k in range(100):
        out = ctl.update(TickInput(q=q, qd=np.zeros(4), target=target, dt=DT, mode=ControlMode.ACTIVE))
        want = np.clip(np.clip(q_ref + out.qd_cmd * DT, q - band, q + band), ctl.q_min, ctl.q_max)
        np.testing.assert_array_equal(out.q_cmd, want)
        assert out.result in (Result.OK, Result.LIMITED)
        assert np.all(np.abs(out.qd_cmd) <= math.radians(25.0) * (1 + 1e-12))
        q_ref = out.q_cmd.copy()
        q = q + out.qd_cmd * DT * (0.5 if k % 2 else 1.0)  # a plant that lags: the band bites


def test_hold_keeps_where_the_boards_were_heading_and_fault_commands_nothing(net) -> None:
    ctl = _controller(net)
    q0 = np.radians(CFG.robot.start_q_deg)
    ctl.reset(q0)
    target = ctl.kin.fk(q0 + np.radians([15.0, 0.0, 0.0, 0.0]))
    q, _ = _run(ctl, q0, target, 30)
    heading = ctl.update(TickInput(q=q, qd=np.zeros(4), target=target, dt=DT, mode=ControlMode.ACTIVE)).q_cmd.copy()
    out = ctl.update(TickInput(q=q, qd=np.zeros(4), target=target, dt=DT, mode=ControlMode.HELD))
    assert out.result == Result.HOLDING and not out.qd_cmd.any()
    np.testing.assert_array_equal(out.q_cmd, heading)
    np.testing.assert_allclose(out.x_ref, ctl.kin.fk(heading), atol=1e-12)
    out = ctl.update(TickInput(q=q, qd=np.zeros(4), target=target, dt=DT, mode=ControlMode.FAULT))
    assert out.result == Result.FAULT and not out.qd_cmd.any() and out.fault is None
    assert np.all(np.isnan(out.x_ref)) and np.all(np.isnan(out.xd_ref)) and np.all(np.isfinite(out.x))


@pytest.mark.parametrize("bad", ["q", "qd"])
def test_a_non_finite_reading_is_a_fault_with_its_reason(net, bad: str) -> None:
    ctl = _controller(net)
    q0 = np.radians(CFG.robot.start_q_deg)
    ctl.reset(q0)
    q, qd = q0.copy(), np.zeros(4)
    (q if bad == "q" else qd)[2] = math.nan
    out = ctl.update(TickInput(q=q, qd=qd, target=np.array(ctl.kin.fk(q0)), dt=DT, mode=ControlMode.ACTIVE))
    assert out.result == Result.FAULT and not out.qd_cmd.any()
    assert out.fault is not None and "non-finite joint" in out.fault
    assert np.all(np.isnan(out.x_ref))


def test_two_controllers_fed_the_same_inputs_agree_bit_for_bit(net) -> None:
    q0 = np.radians(CFG.robot.start_q_deg)
    runs = []
    for _ in range(2):
        ctl = _controller(net)
        ctl.reset(q0)
        target = ctl.kin.fk(q0 + np.radians([25.0, -15.0, 10.0, 10.0]))
        runs.append(_run(ctl, q0, target, 150)[1])
    for a, b in zip(*runs, strict=True):
        assert a[0] == b[0] and a[5] == b[5]
        for u, v in zip(a[1:5], b[1:5], strict=True):
            np.testing.assert_array_equal(u, v)


def _nearest_reachable(kin, p: np.ndarray) -> np.ndarray:
    """The hand position inside the joint limits nearest to p (multi-start bounded least squares)."""
    rng = np.random.default_rng(3)
    best = None
    for q in [0.5 * (kin.q_min + kin.q_max), *rng.uniform(kin.q_min, kin.q_max, size=(24, 4))]:
        r = least_squares(lambda q: kin.fk(q) - p, q, bounds=(kin.q_min, kin.q_max), xtol=1e-14, ftol=1e-14)
        if best is None or r.cost < best.cost:
            best = r
    return kin.fk(best.x)


@pytest.mark.parametrize("q_out_deg", [(179.2, -124.1, -32.7, 55.2), (-32.9, -86.2, 16.9, 28.1),
                                       (-30.7, -42.4, -6.8, 36.5)])
def test_a_target_just_outside_the_limits_ends_at_the_nearest_reachable_point(net, q_out_deg) -> None:
    """The daemon used to call CLIK without the joint bounds: 4.7–38 mm short. With them: within 2 mm.

    The targets are hand positions of postures with one joint 8–30° beyond Table I that no posture inside the
    limits reaches (17–44 mm away from the nearest reachable point)."""
    ctl = _controller(net)
    q0 = np.radians(CFG.robot.start_q_deg)
    target = ctl.kin.fk(np.radians(q_out_deg))
    nearest = _nearest_reachable(ctl.kin, target)
    assert np.linalg.norm(nearest - target) > 0.01, "the test target must really be unreachable"
    ctl.reset(q0)
    q, _ = _run(ctl, q0, target, 1500)
    assert np.all(q >= ctl.q_min - 1e-9) and np.all(q <= ctl.q_max + 1e-9)
    assert np.linalg.norm(ctl.kin.fk(q) - nearest) < 0.002


def test_a_new_target_is_planned_on_at_the_tick_it_arrives(net) -> None:
    """A jump to a new target between planner steps: μ0 is evaluated on it at that tick (issue 13's latency),
    the next sample of the same target waits for the next planner step."""
    cfg = dataclasses.replace(CFG, planner=dataclasses.replace(CFG.planner, kind="cartesian"))
    ctl = build_controller(cfg, load_weights(cfg), HOLD_S, timed=False)
    q0 = np.radians(CFG.robot.start_q_deg)
    ctl.reset(q0)
    a = ctl.kin.fk(q0)
    b = a + np.array([0.0, 0.05, 0.0])
    step = ctl.planner.ticks_per_step
    assert step >= 2
    for k in range(2 * step + 1):  # the first target, then one tick into a planner step
        ctl.update(TickInput(q=q0, qd=np.zeros(4), target=a, dt=DT, mode=ControlMode.ACTIVE, target_time=k * DT))
    before = ctl.planner.planner_steps
    ctl.update(TickInput(q=q0, qd=np.zeros(4), target=b, dt=DT, mode=ControlMode.ACTIVE,
                         target_time=(2 * step + 1) * DT))
    assert ctl.planner.planner_steps == before + 1 and ctl.planner.replans == 1
    ctl.update(TickInput(q=q0, qd=np.zeros(4), target=b, dt=DT, mode=ControlMode.ACTIVE,
                         target_time=(2 * step + 2) * DT))
    assert ctl.planner.planner_steps == before + 1
