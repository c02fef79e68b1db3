"""The ``ik`` planner (jamesd/planner/posture.py): the minimax goal posture and the straight joint move."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from jamesd.config import Config, load
from jamesd.control.kinematics import ArmKinematics
from jamesd.planner.posture import GoalPosture, JointMove, PosturePlanner, minimax_line

ROOT = Path(__file__).resolve().parents[1]

KIN = ArmKinematics(Config().robot)
LO, HI = np.radians(Config().robot.q_min), np.radians(Config().robot.q_max)
MARGIN = math.radians(5.0)
U = math.radians(25.0)
DT = 0.01


def random_reaches(n: int, seed: int, margin_deg: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    m = math.radians(margin_deg)
    out = []
    while len(out) < n:
        a, b = rng.uniform(LO + m, HI - m), rng.uniform(LO + m, HI - m)
        if 0.10 <= np.linalg.norm(KIN.fk(b) - KIN.fk(a)) <= 0.30:
            out.append((a, b))
    return out


def solve(goal: GoalPosture, target: np.ndarray, q_ref: np.ndarray, updates: int = 60) -> np.ndarray:
    for _ in range(updates):
        q = goal.update(target, q_ref)
    return q


def reference_minimax(q0: np.ndarray, target: np.ndarray, starts: list[np.ndarray], lo: np.ndarray,
                      hi: np.ndarray) -> float:
    """min over postures in [lo, hi] on the target of max |q − q0| (SLSQP from the given starts; rad)."""
    best = math.inf
    cons = [{"type": "eq", "fun": lambda z: KIN.fk(z[:4]) - target}]
    for j in range(4):
        cons.append({"type": "ineq", "fun": lambda z, j=j: z[4] - (z[j] - q0[j])})
        cons.append({"type": "ineq", "fun": lambda z, j=j: z[4] + (z[j] - q0[j])})
    for s in starts:
        r = minimize(lambda z: z[4], np.append(s, np.abs(s - q0).max()), constraints=cons, method="SLSQP",
                     bounds=[*zip(lo, hi, strict=True), (0.0, None)], options={"maxiter": 300, "ftol": 1e-12})
        if np.linalg.norm(KIN.fk(r.x[:4]) - target) < 1e-6:
            best = min(best, float(np.abs(r.x[:4] - q0).max()))
    return best


def test_minimax_line_against_a_dense_search() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        d, n = rng.normal(size=5), rng.normal(size=5)
        lo, hi = sorted(rng.uniform(-3, 3, size=2))
        s = minimax_line(d, n, lo, hi)
        grid = np.linspace(lo, hi, 20001)
        dense = np.abs(d[None] + grid[:, None] * n[None]).max(axis=1).min()
        assert lo <= s <= hi
        assert np.abs(d + s * n).max() <= dense + 1e-9


def test_the_goal_reaches_the_target_with_the_smallest_largest_joint_motion() -> None:
    for q0, qg in random_reaches(8, seed=4):
        target = KIN.fk(qg)
        goal = GoalPosture(KIN, LO, HI, margin_rad=MARGIN)
        q = solve(goal, target, q0)
        assert goal.ready and goal.residual_m <= 2e-5
        assert np.all(q >= LO + MARGIN - 1e-12) and np.all(q <= HI - MARGIN + 1e-12)  # inside the margins
        spread = np.abs(q - q0).max()
        assert spread <= np.abs(qg - q0).max() + 1e-9  # no worse than the posture the target was drawn from
        best = reference_minimax(q0, target, [q, qg], LO + MARGIN, HI - MARGIN)
        assert spread <= best * 1.02 + 1e-6  # within 2 % of SLSQP's minimax from the same and more starts


def test_a_target_only_reachable_inside_the_margins_uses_the_full_range() -> None:
    qg = np.array([LO[0] + math.radians(1.0), -0.3, -0.5, HI[3] - math.radians(1.0)])
    target = KIN.fk(qg)
    goal = GoalPosture(KIN, LO, HI, margin_rad=math.radians(20.0))
    q = solve(goal, target, np.radians([60.0, -20.0, -40.0, 40.0]), updates=200)
    if goal.full_range:  # (some other posture inside the margins may reach it; then nothing to check)
        assert np.all(q >= LO - 1e-12) and np.all(q <= HI + 1e-12)
    assert goal.residual_m <= 2e-5


def test_an_unreachable_target_gets_the_nearest_posture() -> None:
    target = np.array([0.9, 0.0, 0.0])  # beyond the arm's reach
    goal = GoalPosture(KIN, LO, HI, margin_rad=MARGIN)
    q = solve(goal, target, np.radians([30.0, -20.0, -30.0, 80.0]), updates=300)
    assert goal.ready and goal.full_range
    assert np.all(q >= LO - 1e-12) and np.all(q <= HI + 1e-12)
    rng = np.random.default_rng(1)
    dense = min(np.linalg.norm(KIN.fk(rng.uniform(LO, HI)) - target) for _ in range(3000))
    assert goal.residual_m <= dense + 1e-4  # at least as near as 3000 random postures


def test_the_work_per_update_is_bounded() -> None:
    goal = GoalPosture(KIN, LO, HI, margin_rad=MARGIN, evaluations_per_tick=3)
    q0, qg = random_reaches(1, seed=8)[0]
    before = goal.evaluations
    goal.update(KIN.fk(qg), q0)
    assert goal.evaluations - before == 3
    solve(goal, KIN.fk(qg), q0)
    assert goal.converged
    before = goal.evaluations
    goal.update(KIN.fk(qg), q0)
    assert goal.evaluations - before == 0  # converged on the same target: nothing to evaluate
    q = goal.q.copy()
    goal.update(KIN.fk(qg) + np.array([1e-4, 0.0, 0.0]), q0)  # the target moved a little: tracked again
    assert 1 <= goal.evaluations - before <= 3 and not np.array_equal(goal.q, q)


def test_a_slowly_moving_target_is_followed_smoothly() -> None:
    q0, qg = random_reaches(1, seed=9)[0]
    goal = GoalPosture(KIN, LO, HI, margin_rad=MARGIN)
    solve(goal, KIN.fk(qg), q0)
    prev = goal.q.copy()
    vel = np.array([0.03, -0.02, 0.01])
    for k in range(1, 100):
        target = KIN.fk(qg) + vel * k * DT
        q = goal.update(target, prev)
        assert goal.restarts == 0 and np.abs(q - prev).max() < math.radians(1.0)  # no jump
        assert goal.residual_m < 1e-4
        qd = goal.goal_velocity(vel, np.zeros(4))
        assert np.linalg.norm(KIN.fk_jac(q)[1] @ qd - vel) < 1e-3 * np.linalg.norm(vel) + 1e-6
        prev = q.copy()


def test_a_seven_joint_arm() -> None:
    cfg = load(ROOT / "examples" / "arm7" / "config.toml")
    kin = ArmKinematics(cfg.robot)
    lo, hi = np.radians(cfg.robot.q_min), np.radians(cfg.robot.q_max)
    rng = np.random.default_rng(2)
    for _ in range(3):
        q0, qg = rng.uniform(lo + 0.3, hi - 0.3), rng.uniform(lo + 0.3, hi - 0.3)
        goal = GoalPosture(kin, lo, hi, margin_rad=MARGIN)
        for _ in range(100):
            q = goal.update(kin.fk(qg), q0)
        assert goal.ready and goal.residual_m <= 2e-5
        assert np.abs(q - q0).max() <= np.abs(qg - q0).max() + 1e-9


def run_move(move: JointMove, q0: np.ndarray, q_goal: np.ndarray, ticks: int, lag: float = 0.0) -> np.ndarray:
    """Commands of ``ticks`` ticks; the arm follows each command exactly (or with a first-order ``lag`` in s)."""
    q, qd = q0.copy(), np.zeros_like(q0)
    move.reset(q0)
    out = []
    for _ in range(ticks):
        c = move.step(q, q_goal, np.zeros_like(q0), DT).copy()
        out.append(c)
        qd = c if lag == 0.0 else qd + (c - qd) * DT / lag
        q = q + qd * DT
    return np.array(out)


def test_the_move_is_a_straight_line_at_the_speed_bound_without_overshoot() -> None:
    accel, jerk = math.radians(400.0), math.radians(4000.0)
    q0 = np.radians([10.0, -20.0, -30.0, 40.0])
    q_goal = q0 + np.radians([30.0, -50.0, 10.0, 0.0])
    for lag in (0.0, 0.03):
        move = JointMove(4, U, accel, accel / jerk, DT)
        cmd = run_move(move, q0, q_goal, 400, lag)
        assert np.abs(cmd).max() <= U * (1 + 1e-12)
        assert np.abs(cmd[:, 1]).max() == pytest.approx(U)  # the bottleneck joint at 25 deg/s
        moving = np.abs(cmd[:, 1]) > 1e-3
        ratio = cmd[moving][:, [0, 2]] / cmd[moving][:, [1]]
        assert np.allclose(ratio, [[-0.6, -0.2]], atol=0.02 if lag else 1e-9)  # in proportion: a straight line
        for j in range(3):  # no joint reverses (with the lag, ignoring the benchmark's 0.5 deg/s)
            v = cmd[:, j][np.abs(cmd[:, j]) > math.radians(0.5 if lag else 0.01)]
            assert np.all(np.sign(v) == np.sign(v[0]))
        assert np.abs(move.q_plan - q_goal).max() < 1e-9
    plan = JointMove(4, U, accel, accel / jerk, DT)
    v = run_move(plan, q0, q_goal, 400)
    assert np.abs(np.diff(v, axis=0)).max() <= accel * DT * (1 + 1e-9)  # the plan's acceleration bound
    assert np.abs(np.diff(v, n=2, axis=0)).max() <= jerk * DT * DT * (1 + 1e-9)  # and its jerk bound


def test_the_plan_waits_for_a_slow_arm() -> None:
    move = JointMove(4, U, math.radians(400.0), 0.1, DT, lead_max_rad=math.radians(0.5))
    q0 = np.zeros(4)
    move.reset(q0)
    q = q0.copy()
    for _ in range(200):  # the arm moves at half the commanded speed
        c = move.step(q, np.full(4, 1.0), np.zeros(4), DT)
        q = q + 0.5 * c * DT
        assert np.abs(move.q_plan - q).max() <= math.radians(0.5) + U * DT
    assert move.waits > 0


def test_the_planner_holds_still_until_its_goal_is_found() -> None:
    q0, qg = random_reaches(1, seed=3)[0]
    p = PosturePlanner(KIN, LO, HI, U, math.radians(400.0), math.radians(4000.0), DT, margin_rad=MARGIN,
                       evaluations_per_tick=1)
    p.reset(q0)
    c = p.step(q0, KIN.fk(qg), np.zeros(3), DT)
    assert not p.goal.ready and np.all(c == 0.0)


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError):
        GoalPosture(KIN, HI, LO)
    with pytest.raises(ValueError):
        GoalPosture(KIN, LO, HI, evaluations_per_tick=0)
    with pytest.raises(ValueError):
        JointMove(4, 0.0, 1.0, 0.1, DT)
    with pytest.raises(ValueError):
        PosturePlanner(KIN, LO, HI, U, 1.0, 0.0, DT)
