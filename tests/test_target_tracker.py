"""The target tracker: the target's velocity from its samples (stamped or not), jumps, staleness, caps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jamesd.planner.target import TargetTracker

DT = 0.01  # control tick (s)
VISION_HZ = 30.0


def feed(tr: TargetTracker, path, seconds: float, *, stamped: bool = True, hz: float = VISION_HZ,
         stamp_offset: float = 1234.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run ``seconds`` of ticks; the vision shows path(sample time) at ``hz``. Returns times, p, v per tick."""
    ts, ps, vs = [], [], []
    for k in range(round(seconds / DT)):
        t = k * DT
        ts_k = math.floor(t * hz + 1e-9) / hz  # the newest sample's time
        p, v = tr.update(np.asarray(path(ts_k), dtype=float), ts_k + stamp_offset if stamped else None, DT)
        ts.append(t)
        ps.append(p.copy())
        vs.append(v.copy())
    return np.array(ts), np.array(ps), np.array(vs)


def test_a_still_target_has_no_velocity_and_is_handed_on_exactly() -> None:
    g = np.array([0.2, -0.1, -0.05])
    for stamped in (True, False):
        tr = TargetTracker()
        _, p, v = feed(tr, lambda t: g, 2.0, stamped=stamped)
        assert np.array_equal(p, np.tile(g, (len(p), 1)))  # bit for bit: no drift from an estimate of 0
        assert np.all(v == 0.0)


@pytest.mark.parametrize("stamped", [True, False])
def test_a_steady_motion_is_estimated_and_extrapolated(stamped: bool) -> None:
    vel = np.array([0.03, -0.02, 0.01])  # m/s
    g0 = np.array([0.2, -0.1, -0.05])
    tr = TargetTracker()
    t, p, v = feed(tr, lambda s: g0 + vel * s, 3.0, stamped=stamped)
    late = t > 0.5
    tol = 1e-9 if stamped else 0.12 * np.linalg.norm(vel)  # unstamped: arrival times on the 10 ms tick grid
    assert np.abs(v[late] - vel).max() <= tol
    # the position handed on is the target now, not the newest (up to 33 ms old) sample: extrapolated from when it
    # arrived (up to a tick after its time: the stamp's clock is the vision's, its latency unknown)
    true_now = g0 + vel * t[late][:, None]
    assert np.linalg.norm(p[late] - true_now, axis=1).max() <= np.linalg.norm(vel) * DT * (1.0 if stamped else 2.5)
    assert tr.jumps == 0 and tr.restarts == 0


def test_the_velocity_is_zero_until_the_window_has_enough_samples() -> None:
    tr = TargetTracker(window_s=0.25, min_samples=3)
    t, _, v = feed(tr, lambda s: np.array([0.1 * s, 0.0, 0.0]), 0.5)
    assert np.all(v[t < 2.0 / VISION_HZ] == 0.0)  # fewer than 3 samples
    assert np.all(v[t >= 0.2][:, 0] > 0.09)


def test_a_jump_is_a_new_target_not_a_velocity() -> None:
    tr = TargetTracker(jump_m=0.02)
    g1, g2 = np.array([0.2, -0.1, -0.05]), np.array([0.25, -0.2, 0.0])
    t, p, v = feed(tr, lambda s: g1 if s < 1.0 else g2, 2.0)
    after = t >= 1.0 + 1.0 / VISION_HZ
    assert tr.jumps == 1
    assert np.all(v == 0.0)  # the samples of each target are still: no velocity ever, not even at the jump
    assert np.array_equal(p[after], np.tile(g2, (int(after.sum()), 1)))


def test_new_marks_the_tick_of_a_new_target_only() -> None:
    tr = TargetTracker(jump_m=0.02)
    news = []
    for k in range(60):  # a path at 30 mm/s sampled every tick, a 5 cm jump at tick 30
        p = np.array([0.2, -0.1 + 0.0003 * k + (0.05 if k >= 30 else 0.0), 0.0])
        tr.update(p, 10.0 + k * DT, DT)
        news.append(tr.new)
    assert [k for k, n in enumerate(news) if n] == [0, 30]


def test_a_stale_target_is_taken_as_still() -> None:
    tr = TargetTracker(timeout_s=0.25)
    vel = np.array([0.05, 0.0, 0.0])
    vs, ps = [], []
    for k in range(200):  # the vision stops publishing at 1 s: the newest sample (and its stamp) stays
        ts = math.floor(min(k * DT, 1.0) * VISION_HZ + 1e-9) / VISION_HZ
        p, v = tr.update(vel * ts, ts, DT)
        vs.append(v.copy())
        ps.append(p.copy())
    t = np.arange(200) * DT
    v, p = np.array(vs), np.array(ps)
    assert np.all(v[(t > 0.5) & (t < 1.0)][:, 0] > 0.049)
    stale = t > 1.0 + 0.25 + 1e-9
    assert np.all(v[stale] == 0.0)
    assert np.array_equal(p[stale], np.tile(vel * 1.0, (int(stale.sum()), 1)))  # where it was last seen


def test_a_glitch_speed_is_capped() -> None:
    tr = TargetTracker(speed_max_m_s=0.1, jump_m=0.05)
    _, _, v = feed(tr, lambda s: np.array([0.3 * s, 0.0, 0.0]), 1.0)  # 0.3 m/s, 1 cm per sample: no jump
    assert np.linalg.norm(v, axis=1).max() <= 0.1 + 1e-12
    assert tr.speed_limited > 0


def test_a_stamp_going_backwards_restarts_the_window() -> None:
    tr = TargetTracker()
    for k in range(20):
        tr.update(np.array([0.005 * k, 0.0, 0.0]), 10.0 + k / 30.0, DT)
    assert tr.v[0] == pytest.approx(0.15)
    tr.update(np.array([0.2, 0.0, 0.0]), 5.0, DT)  # the vision restarted its clock
    assert tr.restarts == 1 and np.all(tr.v == 0.0)


def test_non_finite_input_is_no_new_sample() -> None:
    tr = TargetTracker()
    g = np.array([0.2, 0.0, 0.0])
    tr.update(g, 1.0, DT)
    p, v = tr.update(np.array([math.nan, 0.0, 0.0]), 1.1, DT)
    assert np.array_equal(p, g) and np.all(v == 0.0) and tr.samples == 1
    p, _ = tr.update(g, math.inf, DT)
    assert np.array_equal(p, g) and tr.samples == 1


def test_noise_averages_out_over_the_window() -> None:
    rng = np.random.default_rng(3)
    noise = {}

    def path(s: float) -> np.ndarray:  # 1 mm of vision noise on a still target, the same per sample
        return noise.setdefault(s, rng.normal(0.0, 1e-3, 3))

    tr = TargetTracker(window_s=0.25)
    _, _, v = feed(tr, path, 5.0)
    assert np.linalg.norm(v, axis=1).max() < 0.05  # a 1-mm jitter reads as at most a few cm/s


def test_reset_forgets_the_samples() -> None:
    tr = TargetTracker()
    feed(tr, lambda s: np.array([0.05 * s, 0.0, 0.0]), 1.0)
    assert tr.v[0] > 0.04
    tr.reset()
    p, v = tr.update(np.array([0.3, 0.0, 0.0]), 99.0, DT)
    assert np.all(v == 0.0) and p[0] == 0.3


def test_bad_parameters_are_refused() -> None:
    for kw in ({"window_s": 0.0}, {"jump_m": -1.0}, {"timeout_s": math.nan}, {"speed_max_m_s": math.inf},
               {"min_samples": 1}):
        with pytest.raises(ValueError):
            TargetTracker(**kw)
