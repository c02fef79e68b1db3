"""The safety layer: uniform speed saturation, joint-limit clamp and deceleration margin, non-finite inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jamesd.config import Config, ConfigError, SafetyConfig, from_dict
from jamesd.control.safety import (
    FAULT_COMMAND,
    FAULT_DT,
    FAULT_Q,
    SafetyLayer,
    SafetyResult,
    limit_command,
    velocity_bounds,
)

ROBOT = Config().robot
Q_MIN = np.radians(ROBOT.q_min)
Q_MAX = np.radians(ROBOT.q_max)
Q_MID = 0.5 * (Q_MIN + Q_MAX)
QD_MAX = math.radians(25.0)
MARGIN = math.radians(5.0)
DT = 0.01


@pytest.fixture
def layer() -> SafetyLayer:
    return SafetyLayer(SafetyConfig(), Q_MIN, Q_MAX)


def test_defaults_are_25_deg_s_and_5_deg(layer):
    assert layer.qd_max == pytest.approx(QD_MAX)
    assert layer.margin == pytest.approx(MARGIN)


def test_small_command_far_from_limits_passes_unchanged(layer):
    cmd = np.array([0.1, -0.2, 0.05, 0.3])
    res = layer.apply(Q_MID, cmd, DT)
    np.testing.assert_array_equal(res.qdot, cmd)
    assert not res.saturated and res.scale == 1.0 and not res.limited.any() and res.fault is None


def test_fast_command_is_scaled_uniformly_keeping_its_direction(layer):
    cmd = np.array([2.0, -1.0, 0.5, 0.0])  # rad/s, far above 25 deg/s
    res = layer.apply(Q_MID, cmd, DT)
    assert np.max(np.abs(res.qdot)) == pytest.approx(QD_MAX)
    np.testing.assert_allclose(res.qdot, cmd * (QD_MAX / 2.0))  # same direction, not per-joint clipping
    assert res.saturated and res.scale == pytest.approx(QD_MAX / 2.0) and not res.limited.any()
    assert layer.n_saturated == 1


def test_configured_speed_below_the_ceiling_is_used_and_above_is_refused():
    slow = SafetyLayer(SafetyConfig(qd_max_deg_s=10.0), Q_MIN, Q_MAX)
    res = slow.apply(Q_MID, np.array([1.0, 0, 0, 0]), DT)
    assert res.qdot[0] == pytest.approx(math.radians(10.0))
    with pytest.raises(ValueError, match="qd_max_deg_s"):
        SafetyLayer(SafetyConfig(qd_max_deg_s=30.0), Q_MIN, Q_MAX)
    with pytest.raises(ConfigError, match=r"safety\.qd_max_deg_s"):
        from_dict({"safety": {"qd_max_deg_s": 26.0}})


def test_joint_at_its_limit_stops_only_that_joint(layer):
    q = Q_MID.copy()
    q[1] = Q_MAX[1]
    cmd = np.array([0.1, 0.2, -0.1, 0.1])
    res = layer.apply(q, cmd, DT)
    assert res.qdot[1] == 0.0
    np.testing.assert_array_equal(res.qdot[[0, 2, 3]], cmd[[0, 2, 3]])
    assert res.limited.tolist() == [False, True, False, False] and res.limited_joints() == (1,) and res.saturated


def test_joint_at_its_limit_may_move_back_inward(layer):
    q = Q_MID.copy()
    q[3] = Q_MIN[3]
    res = layer.apply(q, np.array([0.0, 0.0, 0.0, 0.2]), DT)
    assert res.qdot[3] == pytest.approx(0.2) and not res.limited.any()


@pytest.mark.parametrize("side", ["min", "max"])
def test_joint_outside_its_range_only_moves_back_inward(layer, side):
    q = Q_MID.copy()
    q[2] = Q_MIN[2] - 0.3 if side == "min" else Q_MAX[2] + 0.3
    inward = 1.0 if side == "min" else -1.0
    out = layer.apply(q, np.array([0.0, 0.0, -inward * 0.2, 0.0]), DT)
    assert out.qdot[2] == 0.0 and out.limited_joints() == (2,)
    back = layer.apply(q, np.array([0.0, 0.0, inward * 0.2, 0.0]), DT)
    assert back.qdot[2] == pytest.approx(inward * 0.2) and not back.limited.any()


def test_outward_speed_inside_the_margin_is_proportional_to_the_distance(layer):
    for frac in (1.0, 0.5, 0.1, 0.01):
        q = Q_MID.copy()
        q[0] = Q_MAX[0] - frac * MARGIN
        res = layer.apply(q, np.array([10.0, 0.0, 0.0, 0.0]), DT)
        assert res.qdot[0] == pytest.approx(min(QD_MAX * frac, frac * MARGIN / DT), rel=1e-9)


def test_full_speed_approach_decelerates_and_never_crosses_the_limit(layer):
    # one joint pushed outward at full speed for 3 s, at 5 and 20 ms
    for dt in (0.005, 0.02):
        q = Q_MID.copy()
        q[0] = Q_MAX[0] - 3 * MARGIN
        speeds = []
        for _ in range(round(3.0 / dt)):
            res = layer.apply(q, np.array([1.0, 0.0, 0.0, 0.0]), dt)
            q = q + res.qdot * dt
            assert q[0] <= Q_MAX[0]
            speeds.append(res.qdot[0])
        speeds = np.array(speeds)
        assert speeds[0] == pytest.approx(QD_MAX)
        assert np.all(np.diff(speeds) <= 1e-15)  # never accelerates toward the limit
        assert Q_MAX[0] - q[0] < 1e-5  # and gets there (exponentially, rate qd_max/margin = 5/s)


def test_a_long_hold_time_still_cannot_cross_the_limit(layer):
    q = Q_MID.copy()
    q[2] = Q_MAX[2] - math.radians(0.1)  # inside the margin
    res = layer.apply(q, np.array([0.0, 0.0, 5.0, 0.0]), 0.5)
    assert q[2] + res.qdot[2] * 0.5 <= Q_MAX[2]


def test_zero_margin_only_prevents_crossing():
    layer = SafetyLayer(SafetyConfig(limit_margin_deg=0.0), Q_MIN, Q_MAX)
    q = Q_MID.copy()
    q[0] = Q_MAX[0] - 0.001
    res = layer.apply(q, np.array([0.3, 0.0, 0.0, 0.0]), DT)
    assert res.qdot[0] == pytest.approx(0.001 / DT)


def test_limit_clamp_comes_before_scaling(layer):
    # joint 1 is stopped by its limit; the others are scaled for their own speeds only
    q = Q_MID.copy()
    q[1] = Q_MAX[1]
    res = layer.apply(q, np.array([0.2, 5.0, -0.1, 0.0]), DT)
    np.testing.assert_allclose(res.qdot, [0.2, 0.0, -0.1, 0.0])
    assert res.scale == 1.0 and res.limited_joints() == (1,)


@pytest.mark.parametrize(("where", "fault"), [("q", FAULT_Q), ("cmd", FAULT_COMMAND)])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_gives_zero_command_and_a_fault(layer, where, fault, bad):
    q, cmd = Q_MID.copy(), np.full(4, 0.1)
    (q if where == "q" else cmd)[2] = bad
    res = layer.apply(q, cmd, DT)
    np.testing.assert_array_equal(res.qdot, np.zeros(4))
    assert res.fault == fault and res.saturated and res.scale == 0.0
    assert layer.n_faults == 1 and layer.last_fault == fault
    ok = layer.apply(Q_MID, np.full(4, 0.1), DT)  # recovers on the next good tick; the fault stays visible
    assert ok.fault is None and layer.last_fault == fault
    layer.clear_fault()
    assert layer.last_fault is None and layer.n_faults == 1


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf])
def test_bad_period_gives_zero_command_and_a_fault(layer, dt):
    res = layer.apply(Q_MID, np.full(4, 0.1), dt)
    np.testing.assert_array_equal(res.qdot, np.zeros(4))
    assert res.fault == FAULT_DT


def test_wrong_length_is_a_fault_not_an_exception(layer):
    res = limit_command(np.zeros(3), np.zeros(4), DT, Q_MIN, Q_MAX, QD_MAX, MARGIN)
    assert res.fault == FAULT_Q
    res = limit_command(Q_MID, np.zeros(5), DT, Q_MIN, Q_MAX, QD_MAX, MARGIN)
    assert res.fault == FAULT_COMMAND
    res = layer.apply(Q_MID, np.zeros(3), DT)
    assert res.fault == FAULT_COMMAND and res.qdot.shape == (4,) and not res.qdot.any()


def test_result_is_reused_and_the_pure_function_matches_the_layer(layer):
    rng = np.random.default_rng(3)
    first = layer.apply(Q_MID, np.zeros(4), DT)
    buf, limited = first.qdot, first.limited
    for _ in range(200):
        q = rng.uniform(Q_MIN - 0.2, Q_MAX + 0.2)
        cmd = rng.normal(size=4)
        res = layer.apply(q, cmd, DT)
        assert res is first and res.qdot is buf and res.limited is limited
        pure = limit_command(q, cmd, DT, Q_MIN, Q_MAX, QD_MAX, MARGIN, SafetyResult.zeros(4))
        np.testing.assert_array_equal(pure.qdot, res.qdot)
        np.testing.assert_array_equal(pure.limited, res.limited)
        assert (pure.saturated, pure.scale) == (res.saturated, res.scale)


def test_velocity_bounds_are_the_intervals_the_clamp_uses(layer):
    rng = np.random.default_rng(4)
    for _ in range(200):
        q = rng.uniform(Q_MIN - 0.05, Q_MAX + 0.05)
        lo, hi = layer.bounds(q, DT)
        assert np.all(lo <= 0.0) and np.all(hi >= 0.0)
        pure_lo, pure_hi = velocity_bounds(q, DT, Q_MIN, Q_MAX, QD_MAX, MARGIN)
        np.testing.assert_array_equal(pure_lo, lo)
        np.testing.assert_array_equal(pure_hi, hi)
        # a command at the bounds (scaled below qd_max) passes the clamp untouched
        cmd = np.where(rng.random(4) < 0.5, lo, hi)
        cmd = np.where(np.isfinite(cmd), cmd, 0.0)
        cmd = cmd * min(1.0, QD_MAX / max(np.max(np.abs(cmd)), 1e-300))
        res = layer.apply(q, cmd, DT)
        assert not res.limited.any()
        # anything beyond a finite bound is clamped to it
        lo, hi = layer.bounds(q, DT)
        over = np.where(np.isfinite(hi), hi + 0.1, 0.0)
        res = layer.apply(q, over, DT)
        for i in range(4):
            if math.isfinite(hi[i]) and over[i] > 0:
                assert res.qdot[i] <= hi[i] + 1e-15
    assert velocity_bounds([math.nan, 0, 0, 0], DT, Q_MIN, Q_MAX, QD_MAX, MARGIN)[1][0] == 0.0
    for bounds in (velocity_bounds(Q_MID, math.nan, Q_MIN, Q_MAX, QD_MAX, MARGIN), layer.bounds(Q_MID, 0.0)):
        assert [b.tolist() for b in bounds] == [[0.0] * 4, [0.0] * 4]


def test_bad_limits_are_refused_at_construction():
    with pytest.raises(ValueError, match="q_min must be below"):
        SafetyLayer(SafetyConfig(), Q_MAX, Q_MIN)
    with pytest.raises(ValueError, match="n finite"):
        SafetyLayer(SafetyConfig(), Q_MIN[:3], Q_MAX)
    with pytest.raises(ValueError, match="n finite"):
        SafetyLayer(SafetyConfig(), np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="n finite"):
        SafetyLayer(SafetyConfig(), [], [])
    with pytest.raises(ValueError, match="n finite"):
        SafetyLayer(SafetyConfig(), np.full(4, math.nan), Q_MAX)


def _documented_rules(q: np.ndarray, cmd: np.ndarray, dt: float, margin: float, q_min: np.ndarray = Q_MIN,
                      q_max: np.ndarray = Q_MAX) -> tuple[np.ndarray, float, np.ndarray]:
    """The module docstring's rules in numpy (the reference for limit_command): per-joint clamp to the interval a
    limit allows — min(qd_max·d/margin, d/dt·(1 − 1e-12)) toward it at distance d > 0, none at or beyond it — then
    one uniform scale to qd_max. Returns (qdot, scale, limited [n] bool)."""
    ramp = QD_MAX / margin if margin > 0.0 else math.inf
    step = (1.0 - 1e-12) / dt
    d_up, d_down = q_max - q, q - q_min
    with np.errstate(invalid="ignore"):  # inf·0 at zero margin: the d/dt bound decides
        allow_up = np.where(d_up > 0.0, np.fmin(ramp * d_up, step * d_up), 0.0)
        allow_down = np.where(d_down > 0.0, np.fmin(ramp * d_down, step * d_down), 0.0)
    clamped = np.where(cmd > allow_up, allow_up, np.where(-cmd > allow_down, -allow_down, cmd))
    limited = clamped != cmd
    peak = np.abs(clamped).max()
    scale = QD_MAX / peak if peak > QD_MAX else 1.0
    return (clamped * scale if scale != 1.0 else clamped), scale, limited


@pytest.mark.parametrize("margin", [MARGIN, 0.0])
def test_limit_command_is_the_documented_rules_on_random_inputs(layer, margin):
    """Random joint angles inside, at and beyond the limits and commands up to 10x the saturation: the clamp and the
    uniform scaling equal the documented rules, and SafetyLayer.apply and limit_command agree exactly."""
    rng = np.random.default_rng(11)
    for k in range(3000):
        q = rng.uniform(Q_MIN - 0.05, Q_MAX + 0.05)
        if k % 4 == 0:  # exactly at a limit, or a hair inside/outside
            i = int(rng.integers(4))
            q[i] = (Q_MIN[i], Q_MAX[i])[k % 8 // 4] + rng.choice([0.0, 1e-12, -1e-12, 1e-3])
        cmd = rng.normal(0.0, rng.choice([0.05, 0.5, 4.0]), 4)
        if k % 9 == 0:
            cmd[int(rng.integers(4))] = 0.0
        dt = float(rng.choice([DT, 0.05]))
        want, scale, limited = _documented_rules(q, cmd, dt, margin)
        res = limit_command(q, cmd, dt, Q_MIN, Q_MAX, QD_MAX, margin)
        np.testing.assert_allclose(res.qdot, want, rtol=1e-15, atol=0.0)
        assert res.scale == pytest.approx(scale, rel=1e-15) and res.fault is None
        np.testing.assert_array_equal(res.limited, limited)
        assert res.saturated == (scale != 1.0 or limited.any())
        if margin == MARGIN:
            a = layer.apply(q, cmd, dt)
            np.testing.assert_array_equal(a.qdot, res.qdot)
            np.testing.assert_array_equal(a.limited, res.limited)
            assert (a.saturated, a.scale) == (res.saturated, res.scale)
    if margin == MARGIN:
        assert layer.n_calls == 3000 and layer.n_limited > 0 and layer.n_saturated > layer.n_limited


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # 1e308 rad from a limit: an inf bound
def test_huge_finite_values_are_not_taken_for_non_finite_ones(layer):
    q = np.array([1e308, 1e308, -1e308, 0.5])  # far outside the limits, but finite: every joint may only go inward
    res = layer.apply(q, np.array([0.1, 0.1, 0.1, 0.1]), DT)
    assert res.fault is None and res.qdot[0] == 0.0 and res.qdot[1] == 0.0 and res.qdot[2] > 0.0
    res = layer.apply(Q_MID, np.array([1e308, 1e308, 0.0, 0.0]), DT)
    assert res.fault is None and np.max(np.abs(res.qdot)) <= QD_MAX
    res = layer.apply(np.array([1e308, 1e308, 0.0, math.nan]), np.zeros(4), DT)
    assert res.fault == FAULT_Q and not res.qdot.any()


@pytest.mark.parametrize("margin_deg", [5.0, 0.0])
def test_apply_equals_the_documented_rules_exactly_where_the_limits_start_to_bind(margin_deg):
    """Joint angles a hair inside/outside the distance max(margin, qd_max·dt) at which a limit starts to bind a
    command of qd_max, speeds a hair below/above qd_max, several hold times: apply equals the documented rules
    bit for bit (min(ramp·d, step·d) is computed as min(ramp, step)·d: the same float, rounding being monotone)."""
    layer = SafetyLayer(SafetyConfig(limit_margin_deg=margin_deg), Q_MIN, Q_MAX)
    rng = np.random.default_rng(12)
    margin = math.radians(margin_deg)
    changed = 0
    for k in range(6000):
        dt = float(rng.choice([0.005, 0.015, 0.05, 1.0]))
        edge = max(margin, QD_MAX * dt)
        q = rng.uniform(Q_MIN + edge, Q_MAX - edge)
        i = int(rng.integers(4))
        q[i] = (Q_MIN[i] + edge, Q_MAX[i] - edge)[k % 2] * (1.0 + rng.choice([0.0, 1e-15, -1e-15, 1e-6, -1e-6]))
        cmd = rng.uniform(-QD_MAX, QD_MAX, 4)
        cmd[int(rng.integers(4))] = rng.choice([1.0, -1.0]) * QD_MAX * (1.0 + rng.choice([0.0, 1e-16, -1e-16, -1e-3]))
        res = layer.apply(q, cmd, dt)
        want, scale, limited = _documented_rules(q, cmd, dt, margin)
        np.testing.assert_array_equal(res.qdot, want)
        np.testing.assert_array_equal(res.limited, limited)
        assert (res.saturated, res.scale, res.fault) == (scale != 1.0 or limited.any(), scale, None)
        changed += res.saturated
    assert 100 < changed < 5900  # commands changed and unchanged both ran


def test_apply_writes_a_replaced_result_array(layer):
    layer.result.qdot = np.full(4, 9.0)  # a caller swapped the buffer: apply writes the new one
    res = layer.apply(Q_MID, np.array([0.1, -0.1, 0.0, 0.2]), DT)
    assert res.qdot is layer.result.qdot and res.qdot.tolist() == [0.1, -0.1, 0.0, 0.2]


def test_seven_joints_follow_the_documented_rules():
    """Nothing assumes 4 joints: a 7-joint layer with its own limits obeys the same rules, clamps only the joints
    at their limits and reports them per joint."""
    rng = np.random.default_rng(13)
    q_min = np.radians([-95.0, 0.0, -37.0, 15.5, -90.0, -90.0, -20.0])
    q_max = np.radians([10.0, 160.8, 80.0, 106.0, 90.0, 0.0, 40.0])
    layer = SafetyLayer(SafetyConfig(), q_min, q_max)
    assert layer.n_joints == 7 and layer.result.qdot.shape == (7,)
    for k in range(2000):
        q = rng.uniform(q_min - 0.05, q_max + 0.05)
        if k % 3 == 0:
            i = int(rng.integers(7))
            q[i] = (q_min[i], q_max[i])[k % 2]
        cmd = rng.normal(0.0, rng.choice([0.05, 0.5, 4.0]), 7)
        dt = float(rng.choice([DT, 0.05]))
        res = layer.apply(q, cmd, dt)
        want, _, limited = _documented_rules(q, cmd, dt, MARGIN, q_min, q_max)
        np.testing.assert_array_equal(res.qdot, want)
        np.testing.assert_array_equal(res.limited, limited)
        assert res.limited_joints() == tuple(np.flatnonzero(limited).tolist())
        lo, hi = layer.bounds(q, dt)
        assert lo.shape == hi.shape == (7,) and np.all(lo <= 0.0) and np.all(hi >= 0.0)
    assert layer.n_limited > 0
    assert layer.apply(q_min[:4], np.zeros(4), DT).fault == FAULT_Q
