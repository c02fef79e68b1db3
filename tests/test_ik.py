"""Reachability inside the joint limits (jamesd/control/ik.py): verdicts, the work bound, moving targets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from clik_helpers import Q_MAX, Q_MIN, Q_START, arm, arm7
from scipy.optimize import least_squares

from jamesd.control.ik import ReachabilityCheck, halton

KIN = arm()
ARM7 = arm7()
TOL = 0.002


class Counting:
    """The kinematics with a count of fk_jac calls (the check's unit of work)."""

    def __init__(self, kin) -> None:
        self.kin = kin
        self.calls = 0

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.kin.fk(q)

    def fk_jac(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.calls += 1
        return self.kin.fk_jac(q)


def _run(check: ReachabilityCheck, target: np.ndarray | None, q: np.ndarray, max_updates: int = 2000) -> list:
    """Update until the search for ``target`` is over (or ``max_updates``); the verdicts of every call."""
    verdicts = [check.update(target, q)]
    while check.searching and len(verdicts) < max_updates:
        verdicts.append(check.update(target, q))
    assert not check.searching, "the search did not end"
    return verdicts


def _nearest(kin, q_min, q_max, target: np.ndarray, starts: int = 16) -> tuple[np.ndarray, float]:
    """The nearest reachable point: scipy's bounded least squares from a dense set of random postures."""
    rng = np.random.default_rng(99)
    best = min((least_squares(lambda q: kin.fk(q) - target, q0, jac=lambda q: kin.fk_jac(q)[1],
                              bounds=(q_min, q_max), xtol=1e-15, ftol=1e-15, gtol=1e-15)
                for q0 in rng.uniform(q_min, q_max, (starts, len(q_min)))), key=lambda r: r.cost)
    return kin.fk(best.x), math.sqrt(2.0 * best.cost)


def _outside_targets(kin, q_min, q_max, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Targets 1.5–8 cm outside the reachable set, with the nearest reachable point and its distance (the dense
    solve): alternately just beyond the arm's reach in a random direction, and the hand of a posture with two
    joints 15–45° beyond their limits."""
    rng = np.random.default_rng(seed)
    reach = max(float(np.linalg.norm(kin.fk(q))) for q in rng.uniform(q_min, q_max, (2000, len(q_min))))
    out = []
    while len(out) < count:
        if len(out) % 2 == 0:
            u = rng.normal(size=3)
            target = u / np.linalg.norm(u) * (reach + rng.uniform(0.015, 0.05))
        else:
            q = rng.uniform(q_min, q_max)
            for i in rng.choice(len(q_min), 2, replace=False):
                beyond = math.radians(rng.uniform(15.0, 45.0))
                q[i] = q_min[i] - beyond if rng.random() < 0.5 else q_max[i] + beyond
            target = kin.fk(q)
        x_near, d_near = _nearest(kin, q_min, q_max, target)
        if 0.015 < d_near < 0.08:
            out.append((target, x_near, d_near))
    return out


def test_the_current_hand_is_reachable_at_once():
    kin = Counting(KIN)
    check = ReachabilityCheck(kin, Q_MIN, Q_MAX)
    target = KIN.fk(Q_START) + np.array([0.001, 0.0, 0.0])
    assert check.update(target, Q_START) is True  # the new target's update only sets up the seeds: True meanwhile
    assert kin.calls == 0 and check.searching
    assert check.update(target, Q_START) is True  # the current posture, the first seed, is within 2 mm
    assert kin.calls == 1 and not check.searching


def test_no_target_is_none_and_forgets_the_verdict():
    check = ReachabilityCheck(KIN, Q_MIN, Q_MAX)
    assert check.update(None, Q_START) is None
    assert check.update(KIN.fk(Q_START), Q_START) is True
    assert check.update(None, Q_START) is None and check.verdict is None and check.best_q is None
    assert check.update(np.array([math.nan, 0.0, 0.0]), Q_START) is None


@pytest.mark.parametrize("arm_name", ["james", "arm7"])
def test_targets_reached_by_a_posture_inside_the_limits_are_reachable(arm_name):
    kin, q_min, q_max = (KIN, Q_MIN, Q_MAX) if arm_name == "james" else (ARM7, ARM7.q_min, ARM7.q_max)
    counting = Counting(kin)
    check = ReachabilityCheck(counting, q_min, q_max)
    rng = np.random.default_rng(1)
    q_now = 0.5 * (q_min + q_max)
    updates = []
    for _ in range(40):
        target = kin.fk(rng.uniform(q_min, q_max))
        before = counting.calls
        verdicts = _run(check, target, q_now)
        assert verdicts[-1] is True and check.best_residual_m <= TOL
        assert np.all(check.best_q >= q_min) and np.all(check.best_q <= q_max)
        assert np.linalg.norm(kin.fk(check.best_q) - target) <= TOL
        assert counting.calls - before <= check.evaluations_per_update * len(verdicts)  # the work bound
        updates.append(len(verdicts))
    assert np.median(updates) <= 10  # found within a few ticks


@pytest.mark.parametrize(("arm_name", "seed"), [("james", 2), ("arm7", 3)])
def test_targets_a_few_cm_outside_are_unreachable_and_the_best_posture_is_the_nearest_point(arm_name, seed):
    """Targets 1.5–8 cm outside the set the limits allow: False once the search is over;
    the best posture found puts the hand within 2 mm of the nearest reachable point of an independent dense
    multi-start solve (scipy least_squares with bounds)."""
    kin, q_min, q_max = (KIN, Q_MIN, Q_MAX) if arm_name == "james" else (ARM7, ARM7.q_min, ARM7.q_max)
    counting = Counting(kin)
    check = ReachabilityCheck(counting, q_min, q_max)
    q_now = 0.5 * (q_min + q_max)
    for target, x_near, d_near in _outside_targets(kin, q_min, q_max, 4, seed):
        check.reset()
        before = counting.calls
        verdicts = _run(check, target, q_now)
        # no verdict before: taken as reachable while the search runs, then False once and for all
        assert verdicts[-1] is False and verdicts == sorted(verdicts, reverse=True)
        assert counting.calls - before <= check.evaluations_per_update * len(verdicts)
        assert check.best_residual_m > TOL and check.best_residual_m >= d_near - 1e-9
        assert np.linalg.norm(kin.fk(check.best_q) - x_near) <= 0.002
        assert check.best_residual_m - d_near <= 0.001


def test_every_update_does_at_most_its_budget_of_kinematics_evaluations():
    counting = Counting(KIN)
    check = ReachabilityCheck(counting, Q_MIN, Q_MAX, evaluations_per_update=2)
    rng = np.random.default_rng(4)
    target = np.array([0.0, 0.0, -0.8])  # twice the reach: every seed runs to its end
    for k in range(400):
        if k % 50 == 0:
            target = rng.normal(0.0, 0.4, 3)
        before = counting.calls
        check.update(target + 1e-4 * k, Q_START)  # drifting: searches continue, decided ones are followed
        assert counting.calls - before <= 2


def test_the_last_verdict_stands_while_a_new_search_runs():
    check = ReachabilityCheck(KIN, Q_MIN, Q_MAX)
    far = np.array([0.0, 0.0, -0.8])
    assert _run(check, far, Q_START)[-1] is False
    elsewhere = np.array([0.8, 0.0, 0.0])  # also unreachable, far from the first: a new search, False meanwhile
    verdicts = _run(check, elsewhere, Q_START)
    assert len(verdicts) > 1 and set(verdicts) == {False}
    near = KIN.fk(0.3 * Q_MIN + 0.7 * Q_MAX)  # reachable: False until it is found
    verdicts = _run(check, near, Q_START)
    assert verdicts[-1] is True and verdicts.count(True) == 1
    assert ReachabilityCheck(KIN, Q_MIN, Q_MAX).update(far, Q_START) is True  # no verdict yet: taken as reachable


def test_a_target_drifting_out_of_reach_and_back_changes_the_verdict():
    """A target moving 0.5 mm per tick along a ray out of the workspace and back: the check follows it from its
    previous solution (no restart: each move is below restart_m), turns False within a few cm of leaving the
    reachable set (the search for a False verdict takes some 50-100 ticks: 2.5-5 cm of this drift) and True again
    within 0.1 mm of coming back within 2 mm."""
    check = ReachabilityCheck(KIN, Q_MIN, Q_MAX)
    start = KIN.fk(Q_START)
    u = np.array([1.0, 0.0, 0.0])
    path = [start + 0.0005 * k * u for k in range(600)]
    path += path[::-1]
    verdicts = [check.update(p, Q_START) for p in path]
    first_false = verdicts.index(False)
    back_true = first_false + verdicts[first_false:].index(True)
    _, d_out = _nearest(KIN, Q_MIN, Q_MAX, path[first_false])
    _, d_back = _nearest(KIN, Q_MIN, Q_MAX, path[back_true])
    assert TOL < d_out < 0.05 and d_back <= TOL + 1e-4
    assert all(v is False for v in verdicts[first_false:back_true])
    assert all(v is True for v in verdicts[:first_false]) and verdicts[-1] is True


def test_deterministic():
    a, b = ReachabilityCheck(KIN, Q_MIN, Q_MAX), ReachabilityCheck(KIN, Q_MIN, Q_MAX)
    targets = np.random.default_rng(5).normal(0.0, 0.4, (10, 3))
    for k in range(300):
        target = None if k % 97 == 0 else targets[k // 30]
        assert a.update(target, Q_START) == b.update(target, Q_START)
        assert (a.best_q is None and b.best_q is None) or np.array_equal(a.best_q, b.best_q)


def test_halton_points_are_the_radical_inverses():
    np.testing.assert_allclose(halton(4, 2), [[0.5, 1 / 3], [0.25, 2 / 3], [0.75, 1 / 9], [0.125, 4 / 9]])
    assert np.all((halton(50, 7) > 0.0) & (halton(50, 7) < 1.0))


def test_bad_construction_is_refused():
    with pytest.raises(ValueError, match="q_min"):
        ReachabilityCheck(KIN, Q_MAX, Q_MIN)
    with pytest.raises(ValueError, match="tol_m"):
        ReachabilityCheck(KIN, Q_MIN, Q_MAX, tol_m=0.0)
    with pytest.raises(ValueError, match="restart_m"):
        ReachabilityCheck(KIN, Q_MIN, Q_MAX, restart_m=math.nan)
    with pytest.raises(ValueError, match="evaluations_per_update"):
        ReachabilityCheck(KIN, Q_MIN, Q_MAX, evaluations_per_update=0)
