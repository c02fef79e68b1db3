"""Online receding-horizon reference: exact zero-order hold at any dividing period, activation, re-sync, bad and
out-of-workspace targets, and the shipped reach planner's closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jamesd.config import PlannerConfig
from jamesd.planner import network
from jamesd.planner.network import WeightsError
from jamesd.planner.problem import PAPER, POS, VEL, step
from jamesd.planner.rh import ReferencePlanner
from jamesd.training import erim


def _net(seed: int = 0) -> network.Network:
    p = PAPER.replace(name="toy", N=3, nu=6)
    return erim.to_network(erim.init_params(p.N, p.nu, np.random.default_rng(seed)), p)


def _reach_net() -> network.Network:
    path = network.DEFAULT_WEIGHTS
    if not path.exists():
        pytest.fail(f"shipped default weights {path} are missing")
    return network.load(path, period_s=0.01)


@pytest.mark.parametrize("period", [0.02, 0.01, 0.005])
def test_reference_follows_the_trained_discrete_dynamics_at_any_dividing_period(period: float) -> None:
    net = _net()
    target = np.array([0.25, -0.1, 0.3])
    x0 = np.array([0.05, 0.02, -0.04])
    planner = ReferencePlanner(net, period, resync_m=10.0)
    planner.reset(x0)
    # The trained model: ξ_{t+1} = f(ξ_t, μ_0(ξ_t)) with step dt.
    xi = np.zeros((1, 6))
    xi[0, POS] = target - x0
    n = round(net.dt / period)
    for _ in range(12):  # stays inside the trained box (no clipping) with this untrained toy net
        u = net.mu(0, xi)
        xi = step(xi, u, net.dt)
        for _ in range(n):
            x_ref, xd_ref = planner.step(target, planner.x_ref.copy())  # arm follows perfectly
        np.testing.assert_allclose(planner.u, u[0], atol=1e-12)
        np.testing.assert_allclose(x_ref, target - xi[0, POS], atol=1e-12)
        np.testing.assert_allclose(xd_ref, -xi[0, VEL], atol=1e-12)
    assert planner.planner_steps == 12 and planner.resyncs == 0 and planner.clipped == 0


def test_starts_from_the_measured_hand_and_holds_without_target() -> None:
    net = _net()
    planner = ReferencePlanner(net, 0.01, resync_m=0.05)
    x_meas = np.array([0.1, 0.2, 0.3])
    x_ref, xd_ref = planner.step(np.array([np.nan, 0.0, 0.0]), x_meas)
    assert planner.active and planner.bad_targets == 1
    # No valid target yet: ξ = [0, −ẋ*] (hold still) from the measured hand; one tick moves at most U h²/2.
    assert np.abs(x_ref - x_meas).max() <= 0.5 * net.U * 0.01**2 + 1e-15
    assert np.abs(xd_ref).max() <= net.U * 0.01 + 1e-15


def test_bad_target_keeps_the_last_valid_one() -> None:
    net = _net()
    a, b = ReferencePlanner(net, 0.01, 1.0), ReferencePlanner(net, 0.01, 1.0)
    x = np.zeros(3)
    target = np.array([0.2, 0.0, 0.1])
    a.step(target, x)
    b.step(target, x)
    for k in range(20):
        bad = np.array([np.inf, 0.0, 0.0]) if k % 3 == 0 else target
        ra = a.step(bad, a.x_ref.copy())
        rb = b.step(target, b.x_ref.copy())
        np.testing.assert_array_equal(ra[0], rb[0])
    assert a.bad_targets == 7 and b.bad_targets == 0


def test_resync_when_the_arm_is_blocked_so_nothing_winds_up() -> None:
    net = _reach_net()
    resync = PlannerConfig().resync_distance_m
    planner = ReferencePlanner(net, 0.01, resync)
    blocked = np.array([0.0, 0.0, 0.0])
    target = np.array([0.3, 0.0, 0.0])
    worst = 0.0
    for _ in range(300):  # 3 s with the hand stuck
        x_ref, _ = planner.step(target, blocked)
        worst = max(worst, float(np.linalg.norm(x_ref - blocked)))
    assert planner.resyncs >= 1
    # The reference never runs farther from the arm than the re-sync distance plus one tick of motion.
    assert worst <= resync + 0.01
    # Unblocked, it starts from where the arm is (not from a wound-up position).
    planner.step(target, np.array([0.01, 0.0, 0.0]))
    assert np.linalg.norm(planner.x_ref - np.array([0.01, 0.0, 0.0])) <= resync + 0.01


def test_target_far_outside_the_workspace_is_safe() -> None:
    net = _reach_net()
    planner = ReferencePlanner(net, 0.01, resync_m=1e9)  # arm follows the reference exactly
    target = np.array([5.0, -3.0, 20.0])
    speeds = []
    for _ in range(600):
        x_ref, xd_ref = planner.step(target, planner.x_ref.copy())
        assert np.all(np.isfinite(x_ref)) and np.all(np.abs(planner.u) <= net.U + 1e-12)
        speeds.append(np.abs(xd_ref).max())
    assert planner.clipped > 0 and planner.speed_capped > 0
    # The trained box bounds the planner's input and the speed cap its speed (plus one planner step of u).
    assert max(speeds) <= net.in_scale[1] + net.U * net.dt + 1e-12
    assert speeds[-1] > 0.0  # and it still heads for the target


def test_reach_preset_closed_loop_meets_the_issue_goal() -> None:
    """A still target 0.30 m away: within 1 cm in <= 2.5 s, overshoot <= 1 cm (ideal tracking of x*)."""
    net = _reach_net()
    planner = ReferencePlanner(net, 0.01, resync_m=1.0)
    direction = np.array([1.0, 1.0, -0.5]) / np.linalg.norm([1.0, 1.0, -0.5])
    for axis_dir in (np.eye(3)[0], np.eye(3)[1], np.eye(3)[2], direction):
        planner.reset(np.zeros(3))
        target = 0.30 * axis_dir
        t_reach, overshoot = None, 0.0
        for k in range(400):
            x_ref, _ = planner.step(target, planner.x_ref.copy())
            along = float(x_ref @ axis_dir)
            overshoot = max(overshoot, along - 0.30)
            if t_reach is None and np.linalg.norm(x_ref - target) <= 0.01:
                t_reach = (k + 1) * 0.01
        assert t_reach is not None and t_reach <= 2.5, (axis_dir, t_reach)
        assert overshoot <= 0.01
        assert np.linalg.norm(planner.x_ref - target) <= 0.01


def test_step_reuses_its_buffers() -> None:
    planner = ReferencePlanner(_net(), 0.005, 0.05)
    x = np.zeros(3)
    first = planner.step(np.ones(3) * 0.1, x)
    again = planner.step(np.ones(3) * 0.1, x)
    assert all(a is b for a, b in zip(first, again, strict=True))


def test_rejects_incompatible_period_and_bad_resync() -> None:
    with pytest.raises(WeightsError, match="does not divide"):
        ReferencePlanner(_net(), 0.015, 0.05)
    with pytest.raises(ValueError, match="resync_m"):
        ReferencePlanner(_net(), 0.01, 0.0)


class _ArrayPlanner:
    """The planner's previous numpy formulation (frozen here as the reference the float hot path must equal)."""

    def __init__(self, net: network.Network, period_s: float, resync_m: float) -> None:
        self.n = round(net.dt / period_s)
        self.h = period_s
        self.resync2 = resync_m**2
        self.hi = np.asarray(net.in_scale, dtype=float)
        self.vcap = float(np.min(net.in_scale[VEL]))
        self.net = net
        self.x_ref, self.xd_ref, self.u = np.zeros(3), np.zeros(3), np.zeros(3)
        self.target, self.has_target, self.tick, self.active = np.zeros(3), False, 0, False
        self.clipped = self.speed_capped = self.resyncs = self.bad_targets = 0

    def reset(self, x: np.ndarray) -> None:
        self.x_ref[:] = x
        self.xd_ref.fill(0.0)
        self.u.fill(0.0)
        self.tick, self.active = 0, True

    def step(self, target: np.ndarray, x_meas: np.ndarray) -> None:
        if not self.active:
            self.reset(x_meas)
        d = x_meas - self.x_ref
        if float(np.dot(d, d)) > self.resync2:
            self.reset(x_meas)
            self.resyncs += 1
        if math.isfinite(float(np.dot(target, target))):
            self.target[:] = target
            self.has_target = True
        else:
            self.bad_targets += 1
        if self.tick == 0:
            xi = np.zeros(6)
            xi[POS] = self.target - self.x_ref if self.has_target else 0.0
            xi[VEL] = -self.xd_ref
            if (np.abs(xi / self.hi)).max() > 1.0:
                xi = np.clip(xi, -self.hi, self.hi)
                self.clipped += 1
            self.u[:] = self.net.mu(0, xi[None, :])[0]
            for j in range(3):
                xd, u = self.xd_ref[j], self.u[j]
                if (xd >= self.vcap and u > 0.0) or (xd <= -self.vcap and u < 0.0):
                    self.u[j] = 0.0
                    self.speed_capped += 1
        self.x_ref += self.xd_ref * self.h
        self.x_ref += self.u * (0.5 * self.h**2)
        self.xd_ref += self.u * self.h
        self.tick = (self.tick + 1) % self.n


def test_step_equals_the_array_formulation_with_clipping_capping_resyncs_and_bad_targets() -> None:
    """Random targets (some far outside the workspace, some non-finite) and a lagging, sometimes blocked arm: the
    planner gives the reference of the frozen numpy formulation above (to 1e-12) with the same counters."""
    net = _reach_net()
    rng = np.random.default_rng(7)
    bad = np.array([math.nan, 0.0, 0.0])
    new, ref = ReferencePlanner(net, 0.01, 0.05), _ArrayPlanner(net, 0.01, 0.05)
    x = np.zeros(3)
    target = np.zeros(3)
    for k in range(1500):
        if k % 150 == 0:
            target = rng.normal(0.0, 0.3 if k % 300 else 3.0, 3)
        sent = bad if k % 97 == 5 else target
        if k % 400 < 300:  # the arm lags the reference; then it is blocked
            x = x + 0.5 * (ref.x_ref - x)
        x_ref, xd_ref = new.step(sent, x)
        ref.step(sent, x)
        assert x_ref is new.x_ref and xd_ref is new.xd_ref
        np.testing.assert_allclose(x_ref, ref.x_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(xd_ref, ref.xd_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(new.u, ref.u, rtol=0, atol=1e-12)
    assert (new.clipped, new.speed_capped, new.resyncs, new.bad_targets) == (
        ref.clipped, ref.speed_capped, ref.resyncs, ref.bad_targets)
    assert new.clipped > 0 and new.speed_capped > 0 and new.resyncs > 0 and new.bad_targets > 0


def test_reset_takes_the_measured_velocity_and_deactivate_restarts_from_the_hand() -> None:
    planner = ReferencePlanner(_net(), 0.01, 1.0)
    planner.reset(np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.05, 0.0]))
    assert planner.active and planner.xd_ref.tolist() == [0.0, 0.05, 0.0] and not planner.u.any()
    planner.step(np.array([0.2, 0.0, 0.0]), planner.x_ref.copy())
    planner.deactivate()
    hand = np.array([-0.1, 0.2, 0.3])
    x_ref, xd_ref = planner.step(np.array([0.2, 0.0, 0.0]), hand)
    # re-activated at the hand at rest: one tick moves it by at most U h²/2
    net = _net()
    assert planner.active and np.abs(x_ref - hand).max() <= 0.5 * net.U * 0.01**2 + 1e-15
    assert np.abs(xd_ref).max() <= net.U * 0.01 + 1e-15


def test_a_new_target_is_planned_on_at_once_and_then_every_planner_step_again() -> None:
    """new_target=True between planner steps: μ0 is evaluated at that tick on the new target, and from there the
    reference follows the trained discrete dynamics (holds of exactly dt) from the state it had; a moving target's
    next sample (new_target=False) waits for the planner step."""
    net = _net()
    period = 0.005
    n = round(net.dt / period)
    planner = ReferencePlanner(net, period, resync_m=10.0)
    planner.reset(np.array([0.05, 0.02, -0.04]))
    first = np.array([0.25, -0.1, 0.3])
    for _ in range(n + 1):  # one planner step and one tick into the next
        planner.step(first, planner.x_ref.copy())
    assert planner.planner_steps == 2
    planner.step(first + 0.001, planner.x_ref.copy())  # the next sample of a path: no evaluation
    assert planner.planner_steps == 2 and planner.replans == 0
    target = np.array([0.1, 0.2, -0.1])
    xi = np.zeros((1, 6))
    xi[0, POS] = target - planner.x_ref
    xi[0, VEL] = -planner.xd_ref
    planner.step(target, planner.x_ref.copy(), new_target=True)
    assert planner.planner_steps == 3 and planner.replans == 1
    u = net.mu(0, xi)
    np.testing.assert_allclose(planner.u, u[0], atol=1e-12)
    xi = step(xi, u, net.dt)
    for _ in range(n - 1):  # the rest of the fresh planner step
        x_ref, xd_ref = planner.step(target, planner.x_ref.copy())
    np.testing.assert_allclose(x_ref, target - xi[0, POS], atol=1e-12)
    np.testing.assert_allclose(xd_ref, -xi[0, VEL], atol=1e-12)
    assert planner.planner_steps == 3
    for _ in range(3):
        u = net.mu(0, xi)
        xi = step(xi, u, net.dt)
        for _ in range(n):
            x_ref, xd_ref = planner.step(target, planner.x_ref.copy(), new_target=False)
        np.testing.assert_allclose(planner.u, u[0], atol=1e-12)
        np.testing.assert_allclose(x_ref, target - xi[0, POS], atol=1e-12)
    assert planner.planner_steps == 6 and planner.replans == 1


def test_the_target_velocity_enters_xi() -> None:
    """ξ's velocity part is the target's velocity minus ẋ*: a reference at rest on a target moving at v is
    accelerated along v (the still-target ξ would give u = μ0(0))."""
    net = _reach_net()
    planner = ReferencePlanner(net, 0.01, resync_m=10.0)
    x0 = np.array([0.25, -0.15, -0.05])
    planner.reset(x0)
    v = np.array([0.0, 0.03, 0.0])
    planner.step(x0, x0, v)
    still = ReferencePlanner(net, 0.01, resync_m=10.0)
    still.reset(x0)
    still.step(x0, x0)
    assert planner.u[1] - still.u[1] > 0.0
    assert abs(planner.u[1] - still.u[1]) > 10 * max(abs(planner.u[0] - still.u[0]), abs(planner.u[2] - still.u[2]))
    bad = ReferencePlanner(net, 0.01, resync_m=10.0)
    bad.reset(x0)
    bad.step(x0, x0, np.array([math.nan, 0.0, 0.0]))  # a non-finite velocity is taken as still
    np.testing.assert_array_equal(bad.u, still.u)
