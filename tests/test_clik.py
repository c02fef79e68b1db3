"""CLIK (paper section IV): eq. (6) DLS + null space, eq. (7) adaptive damping, eq. (10) PI, closed loops."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from clik_helpers import (
    Q_MAX,
    Q_MIN,
    Q_START,
    QD_MAX,
    arm,
    arm7,
    bounded_solve,
    closed_loop,
    global_nearest,
    just_outside,
)
from scipy.optimize import minimize

from jamesd.config import CLIKConfig, ConfigError, from_dict
from jamesd.control.clik import (
    CLIK,
    adaptive_damping,
    dls_velocity,
    jacobian_sigma_min,
    limit_avoidance_velocity,
    limit_avoidance_weights,
)

KIN = arm()
ARM7 = arm7()
ARM7_START = np.radians([-30.0, 30.0, 20.0, 50.0, 0.0, -20.0, 0.0])
DEFAULT = CLIKConfig()
# σ̄, k̄ of the paper read in decimetres (0.2 dm, 0.1 dm²): damping only near singularities (docs/clik.md)
LIGHT_DAMPING = dataclasses.replace(DEFAULT, sigma_bar=0.02, k_bar=0.001)
STRETCHED = np.radians([60.0, 70.145, -7.459, -10.0])  # elbow straight (board j3 = 0) and j0 = -90: σ_min = 0
ALIGNED = np.radians([60.0, 10.0, 25.0, 90.0])  # board j0 = -90, j2 = 0: shoulder axes aligned, σ_min = 0
ZERO3 = np.zeros(3)


def _svd_sigma_min(J: np.ndarray) -> float:
    return float(np.linalg.svd(J, compute_uv=False)[-1])


# ------------------------------------------------------------------------------------------------------------
# eq. (7) and σ_min


def test_adaptive_damping_is_eq7():
    k_bar, s_bar = 0.1, 0.2
    assert adaptive_damping(0.25, k_bar, s_bar) == 0.0
    assert adaptive_damping(0.2, k_bar, s_bar) == 0.0  # continuous at σ̄
    assert adaptive_damping(0.0, k_bar, s_bar) == k_bar
    assert adaptive_damping(0.1, k_bar, s_bar) == pytest.approx(0.75 * k_bar)
    s = np.linspace(0, 0.3, 301)
    k2 = np.array([adaptive_damping(x, k_bar, s_bar) for x in s])
    assert np.all(np.diff(k2) <= 0)


def test_sigma_min_matches_svd_including_degenerate_matrices():
    rng = np.random.default_rng(0)
    cases = [rng.normal(size=(3, 4)) * rng.choice([1e-3, 0.2, 10.0]) for _ in range(500)]
    cases += [KIN.fk_jac(rng.uniform(Q_MIN, Q_MAX))[1] for _ in range(300)]
    cases += [np.zeros((3, 4)), np.eye(3, 4), 0.3 * np.eye(3, 4), np.full((3, 4), 1e-170)]
    r = rng.normal(size=(2, 4))
    cases += [np.vstack([r, r[0] + r[1]]), np.vstack([r[0], r[0], r[0]])]  # rank 2 and rank 1
    for J in cases:
        s = _svd_sigma_min(J)
        scale = max(float(np.linalg.norm(J, 2)), 1e-300)
        assert jacobian_sigma_min(J) == pytest.approx(s, abs=1e-7 * scale), J


# ------------------------------------------------------------------------------------------------------------
# eq. (6)


@pytest.mark.parametrize("projector", ["exact", "damped"])
def test_dls_velocity_matches_the_matrix_formula(projector):
    rng = np.random.default_rng(1)
    for _ in range(300):
        J = KIN.fk_jac(rng.uniform(Q_MIN - 0.5, Q_MAX + 0.5))[1]
        v, qa = rng.normal(size=3) * 0.1, rng.normal(size=4) * 0.3
        k_bar, s_bar = rng.choice([0.1, 0.001]), rng.choice([0.2, 0.02])
        qd, k2, smin = dls_velocity(J, v, qa, k_bar, s_bar, projector)
        s = _svd_sigma_min(J)
        assert smin == pytest.approx(s, abs=1e-8)
        assert k2 == pytest.approx(adaptive_damping(s, k_bar, s_bar), abs=1e-9)
        J_dls = J.T @ np.linalg.inv(J @ J.T + k2 * np.eye(3))
        if projector == "exact":
            P = np.eye(4) - np.linalg.pinv(J) @ J
            if s < 1e-6:  # the one-dimensional null space is not defined at a singularity
                continue
        else:
            P = np.eye(4) - J_dls @ J
        np.testing.assert_allclose(qd, J_dls @ v + P @ qa, atol=1e-9 * (1 + np.abs(qd).max()))


@pytest.mark.parametrize("cfg", [DEFAULT, LIGHT_DAMPING, dataclasses.replace(DEFAULT, null_projector="damped")],
                         ids=["paper-damping", "light-damping", "damped-projector"])
def test_step_is_eqs_6_7_10_tick_after_tick(cfg):
    """CLIK.step against the documented equations in matrix form (numpy SVD, inverse, pseudo-inverse) over a run of
    random ticks with the PI integral and its anti-windup."""
    rng = np.random.default_rng(3)
    clik = CLIK(cfg, Q_MIN, Q_MAX)
    kp, ki, dt = cfg.ke * cfg.tau_e, cfg.ke, 0.01
    z = np.zeros(3)  # ∫e dt of eq. (10)
    checked = 0
    buffer = clik.step(ZERO3, ZERO3, ZERO3, KIN.fk_jac(Q_START)[1], Q_START, dt, saturated=True)
    for k in range(600):
        q = rng.uniform(Q_MIN, Q_MAX)
        x, J = KIN.fk_jac(q)
        e = rng.normal(0.0, 0.004 if k % 3 else 0.05, 3)
        x_ref, xd_ref = x + e, rng.normal(0.0, 0.05, 3)
        saturated = k % 5 == 0
        v = xd_ref + kp * e + ki * z
        s = _svd_sigma_min(J)
        k2 = adaptive_damping(s, cfg.k_bar, cfg.sigma_bar)
        J_dls = J.T @ np.linalg.inv(J @ J.T + k2 * np.eye(3))
        P = np.eye(4) - (np.linalg.pinv(J) if cfg.null_projector == "exact" else J_dls) @ J
        want = J_dls @ v + P @ limit_avoidance_velocity(q, Q_MIN, Q_MAX, cfg.null_gain)
        got = clik.step(x_ref, xd_ref, x, J, q, dt, saturated)
        assert got is buffer  # the controller's own buffer, every tick
        assert clik.last_sigma_min == pytest.approx(s, rel=1e-12, abs=1e-15) and not clik.last_held.any()
        assert clik.last_error_norm == pytest.approx(float(np.linalg.norm(e)), rel=1e-12)
        if s > 1e-3:  # away from singularities the matrix formulas are accurate enough to compare at 1e-12
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * (1.0 + np.abs(want).max()))
            assert clik.last_k2 == pytest.approx(k2, abs=1e-12)
            checked += 1
        if not saturated and np.linalg.norm(e) < cfg.integral_zone_m:
            z = np.clip(z + e * dt, -cfg.integral_limit_m, cfg.integral_limit_m)
        np.testing.assert_allclose(clik.integral, z, rtol=0, atol=1e-15)
    assert checked > 500 and np.abs(z).max() > 0.0


def test_exact_null_space_motion_does_not_move_the_hand_and_damped_leaks():
    rng = np.random.default_rng(2)
    leaks = []
    for _ in range(200):
        q = rng.uniform(Q_MIN, Q_MAX)
        J = KIN.fk_jac(q)[1]
        qa = limit_avoidance_velocity(q, Q_MIN, Q_MAX, 0.5)
        exact, _, _ = dls_velocity(J, ZERO3, qa, DEFAULT.k_bar, DEFAULT.sigma_bar, "exact")
        damped, _, _ = dls_velocity(J, ZERO3, qa, DEFAULT.k_bar, DEFAULT.sigma_bar, "damped")
        assert np.linalg.norm(J @ exact) < 1e-12
        leaks.append(np.linalg.norm(J @ damped) / max(np.linalg.norm(J @ qa), 1e-12))
    assert np.median(leaks) > 0.3  # with σ̄ = 0.2 m/rad the paper's I − J_DLS J passes most of qdot_a through


def test_dls_output_is_bounded_at_singular_configurations():
    for q in (STRETCHED, ALIGNED):
        J = KIN.fk_jac(q)[1]
        assert _svd_sigma_min(J) < 1e-9
        for v in np.vstack([np.eye(3), -np.eye(3), np.ones((1, 3)) / math.sqrt(3)]):
            qd, k2, smin = dls_velocity(J, v, np.zeros(4), DEFAULT.k_bar, DEFAULT.sigma_bar)
            assert smin < 1e-7 and k2 == pytest.approx(DEFAULT.k_bar)
            # ‖J_DLS‖ = max σ/(σ² + k²) ≤ 1/(2k): 1 m/s never gives more than 1.58 rad/s
            assert np.linalg.norm(qd) <= 1.0 / (2.0 * math.sqrt(k2)) + 1e-12
            assert np.all(np.isfinite(qd))


def test_k2_follows_eq7_through_a_singularity_and_the_command_stays_continuous():
    # sweep q0 across the aligned-axes singularity at 60 deg (passing within 0.01 deg of it); both eq. (7)
    # branches with σ̄ = 0.02 m/rad. (Exactly at it the 1-D null direction is undefined and the null term is off.)
    for cfg in (DEFAULT, LIGHT_DAMPING):
        clik = CLIK(cfg, Q_MIN, Q_MAX)
        prev = None
        branches = set()
        for q0 in np.radians(np.linspace(40.0, 80.0, 801) + 0.01):
            q = ALIGNED.copy()
            q[0] = q0
            x, J = KIN.fk_jac(q)
            qd = clik.step(x + np.array([0.01, 0.0, 0.0]), ZERO3, x, J, q, 0.01).copy()
            s = _svd_sigma_min(J)
            assert clik.last_sigma_min == pytest.approx(s, abs=1e-7)
            assert clik.last_k2 == pytest.approx(adaptive_damping(s, cfg.k_bar, cfg.sigma_bar), abs=1e-8)
            branches.add(clik.last_k2 == 0.0)
            v_norm = np.linalg.norm(cfg.ke * cfg.tau_e * np.array([0.01, 0.0, 0.0]) + cfg.ke * clik.integral)
            null_max = cfg.null_gain * np.max(limit_avoidance_weights(Q_MIN, Q_MAX)) * np.max(Q_MAX - Q_MIN)
            assert np.linalg.norm(qd) <= v_norm / (2 * math.sqrt(max(clik.last_k2, 1e-300))) + 2 * null_max
            if prev is not None and cfg is DEFAULT:
                assert np.linalg.norm(qd - prev) < 0.05  # rad/s per 0.05 deg of q0: no jump at the singularity
            prev = qd
        assert branches == ({False} if cfg is DEFAULT else {False, True})


def test_limit_avoidance_is_the_gradient_of_liegeois_distance():
    span = Q_MAX - Q_MIN
    mid = 0.5 * (Q_MIN + Q_MAX)

    def w(q):
        return -np.sum(((q - mid) / span) ** 2) / 8.0  # −(1/2n) Σ ((q − q̄)/Δ)², n = 4

    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.uniform(Q_MIN - 0.3, Q_MAX + 0.3)
        grad = np.array([(w(q + h) - w(q - h)) / 2e-6 for h in np.eye(4) * 1e-6])
        scale = 4 * np.mean(span) ** 2  # n·Δ̄²: makes the gain 1/s
        np.testing.assert_allclose(limit_avoidance_velocity(q, Q_MIN, Q_MAX, 0.5), 0.5 * scale * grad, rtol=1e-6)


# ------------------------------------------------------------------------------------------------------------
# any number of joints


def _matrix_dls(J: np.ndarray, v: np.ndarray, qa: np.ndarray, k_bar: float, s_bar: float,
                projector: str) -> tuple[np.ndarray, float]:
    """Eq. (6)-(7) as the paper writes them, in matrices: σ_min from the eigenvalues of J Jᵀ, the inverse of the
    damped 3×3 system, the projector from numpy's pseudo-inverse (none when det(J Jᵀ) < 1e-24; the determinant by
    Cauchy–Binet, the sum of the squared 3×3 minors of J, which stays accurate near 0 where an LU of J Jᵀ does
    not)."""
    n = J.shape[1]
    det_jjt = sum(np.linalg.det(J[:, list(cols)]) ** 2 for cols in itertools.combinations(range(n), 3))
    s = math.sqrt(max(float(np.linalg.eigvalsh(J @ J.T)[0]), 0.0))
    k2 = adaptive_damping(s, k_bar, s_bar)
    J_dls = J.T @ np.linalg.inv(J @ J.T + k2 * np.eye(3))
    if projector == "damped":
        P = np.eye(n) - J_dls @ J
    elif det_jjt < 1e-24:
        P = np.zeros((n, n))
    else:
        P = np.eye(n) - np.linalg.pinv(J) @ J
    return J_dls @ v + P @ qa, k2


@pytest.mark.parametrize("projector", ["exact", "damped"])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 9])
def test_dls_velocity_is_the_matrix_formula_for_any_number_of_joints(n, projector):
    rng = np.random.default_rng(20 + n)
    for k in range(200):
        J = rng.normal(size=(3, n)) * rng.choice([0.05, 0.2, 1.0])
        if n == 7 and k % 2:
            J = ARM7.fk_jac(rng.uniform(ARM7.q_min, ARM7.q_max))[1]
        v, qa = rng.normal(size=3) * 0.1, rng.normal(size=n) * 0.3
        qd, k2, smin = dls_velocity(J, v, qa, DEFAULT.k_bar, DEFAULT.sigma_bar, projector)
        want, want_k2 = _matrix_dls(J, v, qa, DEFAULT.k_bar, DEFAULT.sigma_bar, projector)
        assert qd.shape == (n,) and k2 == pytest.approx(want_k2, abs=1e-12)
        assert smin == (0.0 if n < 3 else pytest.approx(_svd_sigma_min(J), rel=1e-12))
        np.testing.assert_allclose(qd, want, rtol=0, atol=1e-12 * (1.0 + np.abs(want).max()))
        if projector == "exact" and n > 3:  # the null-space term does not move the hand
            qd0, _, _ = dls_velocity(J, v, np.zeros(n), DEFAULT.k_bar, DEFAULT.sigma_bar)
            assert np.linalg.norm(J @ (qd - qd0)) < 1e-12


def test_sigma_min_of_any_number_of_joints_is_the_root_of_the_least_eigenvalue_of_j_jt():
    rng = np.random.default_rng(6)
    for n in range(1, 9):
        for _ in range(50):
            J = rng.normal(size=(3, n)) * rng.choice([1e-3, 0.2, 10.0])
            lam = float(np.linalg.eigvalsh(J @ J.T)[0])
            want = math.sqrt(lam) if n >= 3 else 0.0  # J Jᵀ is singular with fewer than 3 joints
            assert jacobian_sigma_min(J) == pytest.approx(want, abs=1e-7 * float(np.linalg.norm(J, 2)))
    assert math.isnan(jacobian_sigma_min(np.full((3, 5), math.nan)))


def test_the_exact_null_space_of_seven_joints_is_four_dimensional_and_off_at_a_rank_loss():
    rng = np.random.default_rng(8)
    for _ in range(100):
        J = ARM7.fk_jac(rng.uniform(ARM7.q_min, ARM7.q_max))[1]
        P = np.column_stack([dls_velocity(J, ZERO3, e, DEFAULT.k_bar, DEFAULT.sigma_bar)[0] for e in np.eye(7)])
        np.testing.assert_allclose(P, np.eye(7) - np.linalg.pinv(J) @ J, atol=1e-10)
        assert np.linalg.matrix_rank(P, tol=1e-8) == 4 and np.abs(J @ P).max() < 1e-12
    J = rng.normal(size=(3, 7))
    J[2] = J[0] + J[1]  # rank 2: det(J Jᵀ) = 0, no null motion (as with 4 joints)
    qd, _, _ = dls_velocity(J, ZERO3, rng.normal(size=7), DEFAULT.k_bar, DEFAULT.sigma_bar)
    assert not qd.any()


def _reference_held_step(clik_cfg: CLIKConfig, J: np.ndarray, v: np.ndarray, qa: np.ndarray, lo: np.ndarray,
                         hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The hold-at-bounds rule of CLIK.step, written independently: solve eq. (6) for all joints; while a free joint
    leaves [lo, hi], hold the one that overshoots by the largest factor (a bound of 0 toward the motion: infinite)
    at its bound, delete the held joints' columns and qdot_a entries and solve again for the rest of v."""
    n = J.shape[1]
    held = np.zeros(n, dtype=bool)
    qd, _ = _matrix_dls(J, v, qa, clik_cfg.k_bar, clik_cfg.sigma_bar, clik_cfg.null_projector)
    for _ in range(n - 1):
        over = ((qd > hi) | (qd < lo)) & ~held
        if not over.any():
            break
        factor = np.full(n, -np.inf)
        for i in np.flatnonzero(over):
            bound = hi[i] if qd[i] > hi[i] else lo[i]
            factor[i] = qd[i] / bound if qd[i] * bound > 0 else np.inf
        i = int(np.argmax(factor))
        held[i] = True
        qd[i] = np.clip(qd[i], lo[i], hi[i])
        keep = np.flatnonzero(~held)
        sub, _ = _matrix_dls(J[:, keep], v - J[:, held] @ qd[held], qa[keep], clik_cfg.k_bar, clik_cfg.sigma_bar,
                             clik_cfg.null_projector)
        qd[keep] = sub
    return qd, held


@pytest.mark.parametrize("cfg", [DEFAULT, dataclasses.replace(DEFAULT, null_projector="damped")],
                         ids=["exact", "damped"])
@pytest.mark.parametrize("arm_name", ["james", "arm7"])
def test_step_with_bounds_is_the_hold_and_resolve_rule_for_any_number_of_joints(arm_name, cfg):
    """Random postures, references and tight random intervals (some joints allowed no motion at all): CLIK.step
    with bounds equals the independent formulation above to 1e-12, joints held and all."""
    kin, q_min, q_max = (KIN, Q_MIN, Q_MAX) if arm_name == "james" else (ARM7, ARM7.q_min, ARM7.q_max)
    n = len(q_min)
    rng = np.random.default_rng(9)
    clik = CLIK(cfg, q_min, q_max)
    kp, held_counts = cfg.ke * cfg.tau_e, set()
    for _ in range(400):
        q = rng.uniform(q_min, q_max)
        x, J = kin.fk_jac(q)
        x_ref = x + rng.normal(0.0, 0.03, 3)
        width = rng.choice([0.1, 0.5, 5.0])
        lo, hi = -rng.uniform(0.0, width, n), rng.uniform(0.0, width, n)
        lo[rng.random(n) < 0.1] = 0.0
        hi[rng.random(n) < 0.1] = 0.0
        clik.reset()
        got = clik.step(x_ref, ZERO3, x, J, q, 0.01, True, (lo, hi))
        qa = limit_avoidance_velocity(q, q_min, q_max, cfg.null_gain)
        want, held = _reference_held_step(cfg, J, kp * (x_ref - x), qa, lo, hi)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * (1.0 + np.abs(want).max()))
        np.testing.assert_array_equal(clik.last_held, held)
        held_counts.add(int(held.sum()))
    assert {0, 1, 2} <= held_counts  # free, one and several joints held all ran


def test_a_seven_joint_clik_tracks_a_reference_with_the_null_space_pulling_to_mid_range():
    goal = ARM7.fk(ARM7_START + np.radians([10.0, -15.0, 10.0, 20.0, -10.0, 5.0, 5.0]))
    tr = closed_loop(lambda t: (goal, ZERO3), 15.0, kin=ARM7, q0=ARM7_START, q_min=ARM7.q_min, q_max=ARM7.q_max)
    err = np.linalg.norm(tr.x - goal, axis=1)
    assert np.max(err[-500:]) < 1e-3
    assert np.all(np.abs(tr.qdot) <= QD_MAX * (1 + 1e-12))
    assert np.all((tr.q >= ARM7.q_min - 1e-12) & (tr.q <= ARM7.q_max + 1e-12))
    # the redundancy is used to stay nearer mid-range (Liégeois' w larger) than without the null-space term
    plain = closed_loop(lambda t: (goal, ZERO3), 15.0, kin=ARM7, q0=ARM7_START, q_min=ARM7.q_min, q_max=ARM7.q_max,
                        cfg=dataclasses.replace(DEFAULT, null_gain=0.0))
    assert np.max(np.linalg.norm(plain.x - goal, axis=1)[-500:]) < 1e-3

    def w(q: np.ndarray) -> float:
        return -float(np.sum(((q - 0.5 * (ARM7.q_min + ARM7.q_max)) / (ARM7.q_max - ARM7.q_min)) ** 2)) / 14.0

    assert w(tr.q[-1]) > w(plain.q[-1])
    # holding the hand still in a posture near the limits, the null-space term alone moves the joints toward
    # mid-range without moving the hand
    q0 = ARM7.q_min + 0.85 * (ARM7.q_max - ARM7.q_min)
    still = ARM7.fk(q0)
    hold = closed_loop(lambda t: (still, ZERO3), 10.0, kin=ARM7, q0=q0, q_min=ARM7.q_min, q_max=ARM7.q_max)
    assert np.max(np.linalg.norm(hold.x - still, axis=1)) < 1e-3
    assert w(hold.q[-1]) > 0.5 * w(q0)


# ------------------------------------------------------------------------------------------------------------
# the PI regulator's state


def test_pi_terms_and_integral_with_anti_windup():
    cfg = dataclasses.replace(LIGHT_DAMPING, null_gain=0.0)
    clik = CLIK(cfg, Q_MIN, Q_MAX)
    q = Q_START
    x, J = KIN.fk_jac(q)
    e = np.array([0.004, -0.002, 0.001])
    qd = clik.step(x + e, ZERO3, x, J, q, 0.01).copy()
    np.testing.assert_allclose(J @ qd, cfg.ke * cfg.tau_e * e, rtol=1e-9)  # undamped here: J qdot = Kp e
    np.testing.assert_allclose(clik.integral, e * 0.01)
    clik.step(x + e, ZERO3, x, J, q, 0.01, saturated=True)
    np.testing.assert_allclose(clik.integral, e * 0.01)  # held while saturated
    for _ in range(10_000):
        clik.step(x + e, ZERO3, x, J, q, 0.01)
    assert np.all(np.abs(clik.integral) <= cfg.integral_limit_m)
    assert clik.integral[0] == pytest.approx(cfg.integral_limit_m)  # bounded, per component
    qd = clik.step(x + e, ZERO3, x, J, q, 0.01).copy()
    np.testing.assert_allclose(J @ qd, cfg.ke * cfg.tau_e * e + cfg.ke * clik.integral, rtol=1e-9)
    clik.reset()
    np.testing.assert_array_equal(clik.integral, ZERO3)
    far = np.array([cfg.integral_zone_m * 1.01, 0.0, 0.0])
    clik.step(x + far, ZERO3, x, J, q, 0.01)
    np.testing.assert_array_equal(clik.integral, ZERO3)  # outside the integration zone: no growth
    for bad_dt in (0.0, -0.01, math.nan, math.inf):
        clik.step(x + e, ZERO3, x, J, q, bad_dt)
    np.testing.assert_array_equal(clik.integral, ZERO3)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy reports the overflow it turns into inf/NaN
def test_non_finite_inputs_do_not_raise_or_poison_the_integral():
    clik = CLIK(DEFAULT, Q_MIN, Q_MAX)
    x, J = KIN.fk_jac(Q_START)
    for bad in (math.nan, math.inf, -math.inf, 1e308):
        for which in range(4):
            args = [x + 0.001, ZERO3.copy(), x.copy(), J.copy()]
            args[which].flat[0] = bad
            clik.step(*args, Q_START, 0.01, False, ([-1.0] * 4, [1.0] * 4))
            assert np.all(np.isfinite(clik.integral))
    huge = np.full((3, 4), 1e200)
    assert not np.all(np.isfinite(clik.step(x, ZERO3, x, huge, Q_START, 0.01)))  # overflow -> NaN, no raise


def test_a_joint_held_at_its_bound_leaves_the_others_to_realize_v():
    cfg = dataclasses.replace(LIGHT_DAMPING, null_gain=0.0)
    clik = CLIK(cfg, Q_MIN, Q_MAX)
    q = Q_START
    x, J = KIN.fk_jac(q)
    e = np.array([0.002, 0.001, -0.001])
    free = clik.step(x + e, ZERO3, x, J, q, 0.01).copy()
    # hold the fastest joint among those whose removal leaves the other three well conditioned
    i = max((j for j in range(4) if _svd_sigma_min(np.delete(J, j, axis=1)) > cfg.sigma_bar),
            key=lambda j: abs(free[j]))
    lo, hi = [-np.inf] * 4, [np.inf] * 4
    lo[i] = hi[i] = 0.0  # joint i may not move at all
    clik.reset()
    held = clik.step(x + e, ZERO3, x, J, q, 0.01, False, (lo, hi)).copy()
    assert free[i] != 0.0 and held[i] == 0.0 and clik.last_held.tolist() == [j == i for j in range(4)]
    np.testing.assert_allclose(J @ held, cfg.ke * cfg.tau_e * e, rtol=1e-9)  # and still give the hand motion


def test_clik_refuses_bad_configuration_and_config_validates_new_fields():
    with pytest.raises(ValueError, match="null_projector"):
        CLIK(dataclasses.replace(DEFAULT, null_projector="none"), Q_MIN, Q_MAX)
    with pytest.raises(ValueError, match="q_min < q_max"):
        CLIK(DEFAULT, Q_MAX, Q_MIN)
    with pytest.raises(ConfigError, match=r"clik\.null_projector"):
        from_dict({"clik": {"null_projector": "pinv"}})
    with pytest.raises(ConfigError, match=r"clik\.integral_zone_m"):
        from_dict({"clik": {"integral_zone_m": 0.0}})
    assert from_dict({"clik": {"null_projector": "damped"}}).clik.null_projector == "damped"


# ------------------------------------------------------------------------------------------------------------
# closed loops: integrate q with the safe command (pure kinematics, 10 ms)


def _static(x_ref: np.ndarray):
    return lambda t: (x_ref, ZERO3)


def _circle(center: np.ndarray, radius: float, freq_hz: float, t_stop: float = math.inf):
    w = 2 * math.pi * freq_hz

    def ref(t: float):
        t = min(t, t_stop)
        moving = t < t_stop
        x = center + radius * np.array([math.cos(w * t), math.sin(w * t), 0.0])
        xd = radius * w * np.array([-math.sin(w * t), math.cos(w * t), 0.0]) if moving else ZERO3
        return x, xd

    return ref


def _reachable_goal() -> np.ndarray:
    return KIN.fk(Q_START + np.radians([15.0, -20.0, 10.0, -25.0]))


def test_static_reference_is_reached_to_below_1_mm_with_the_default_gains():
    goal = _reachable_goal()
    assert np.linalg.norm(goal - KIN.fk(Q_START)) > 0.05
    tr = closed_loop(_static(goal), 15.0)
    err = np.linalg.norm(tr.x - goal, axis=1)
    assert np.max(err[-500:]) < 1e-3  # the last 5 s
    assert np.all(np.abs(tr.qdot) <= QD_MAX * (1 + 1e-12))
    assert np.all((tr.q >= Q_MIN - 1e-12) & (tr.q <= Q_MAX + 1e-12))


@pytest.mark.parametrize("dt", [0.005, 0.01, 0.02])
def test_gains_are_continuous_time_the_same_response_at_5_to_20_ms(dt):
    # a 2 mm step stays linear (no saturation; no damping with LIGHT_DAMPING), so each Cartesian error component
    # follows the explicit-Euler PI loop e' = e − dt·(K_p e + K_i z), z' = z + dt·e, K_p = K_e·τ_e, K_i = K_e
    cfg = dataclasses.replace(LIGHT_DAMPING, null_gain=0.0)
    x0 = KIN.fk(Q_START)
    e0 = 0.002
    tr = closed_loop(_static(x0 + np.array([e0, 0.0, 0.0])), 0.4, dt=dt, cfg=cfg)
    assert not tr.saturated.any()
    err = np.linalg.norm(tr.x - tr.x_ref, axis=1)
    kp, ki = cfg.ke * cfg.tau_e, cfg.ke
    e, z, model = e0, 0.0, []
    for _ in range(len(err)):
        model.append(e)
        e, z = e - dt * (kp * e + ki * z), z + dt * e
    k = round(0.2 / dt)
    assert err[k] == pytest.approx(model[k], rel=0.03)
    # the time to a tenth of the step is the continuous ln(10)/K_p = 0.15 s at every period (±20 %)
    t10 = np.argmax(err < e0 / 10) * dt
    assert t10 == pytest.approx(math.log(10.0) / kp, rel=0.2)


def test_moving_reference_is_tracked_to_below_1_mm_with_light_damping():
    center = KIN.fk(Q_START) + np.array([-0.03, 0.0, 0.0])
    ref = _circle(center, 0.03, 0.2)  # 3 cm radius, 3.8 cm/s
    tr = closed_loop(ref, 12.0, cfg=LIGHT_DAMPING, q0=Q_START)
    err = np.linalg.norm(tr.x - tr.x_ref, axis=1)
    assert np.max(err[-700:]) < 1e-3  # steady: the last 7 s (1.4 turns)


def test_moving_reference_with_the_paper_damping_lags_then_settles_below_1_mm():
    # σ̄ = 0.2 m/rad damps everywhere on this arm: the hand lags a moving reference by millimetres (eq. (7)
    # damping k²/σ² × |x*dot|/K_p), and settles once the reference stops (docs/clik.md)
    center = KIN.fk(Q_START) + np.array([-0.03, 0.0, 0.0])
    tr = closed_loop(_circle(center, 0.03, 0.2, t_stop=8.0), 16.0)
    err = np.linalg.norm(tr.x - tr.x_ref, axis=1)
    lag = np.max(err[300:800])
    assert 1e-3 < lag < 0.02
    assert np.max(err[-200:]) < 1e-3


def _nearest_reachable(target: np.ndarray) -> tuple[np.ndarray, float]:
    best = None
    rng = np.random.default_rng(0)
    for _ in range(8):
        res = minimize(lambda q: np.sum((KIN.fk(q) - target) ** 2), rng.uniform(Q_MIN, Q_MAX), method="L-BFGS-B",
                       bounds=list(zip(Q_MIN, Q_MAX, strict=True)), options={"ftol": 1e-15, "gtol": 1e-12})
        if best is None or res.fun < best.fun:
            best = res
    return KIN.fk(best.x), math.sqrt(best.fun)


@pytest.mark.parametrize("direction", [(0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.6, -0.5, -0.4)])
def test_unreachable_reference_settles_at_the_nearest_reachable_point_without_oscillation(direction):
    target = 0.8 * np.array(direction) / np.linalg.norm(direction)  # twice the arm's reach
    x_near, d_near = _nearest_reachable(target)
    tr = closed_loop(_static(target), 30.0)
    dist = np.linalg.norm(tr.x - target, axis=1)
    assert dist[-1] - d_near < 1e-4  # as close as anything reachable, to 0.1 mm
    assert np.linalg.norm(tr.x[-1] - x_near) < 1e-3
    assert np.max(np.diff(dist)) < 1e-7  # never moves away from the target: no oscillation
    assert np.linalg.norm(tr.x[-1] - tr.x[-100]) < 1e-4  # settled (last second)
    assert np.all(tr.integral == 0.0)  # |e| never entered the integration zone: no windup


AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
# Rays along the six axes from each arm's start posture. Along +z the 7-joint arm's nearest reachable point lies on
# another branch of postures, which a local method cannot cross to (4.7 cm away):
# test_a_target_whose_nearest_point_is_on_another_branch_settles_at_a_local_minimum.
JUST_OUTSIDE = [("james", d) for d in AXES] + [("arm7", d) for d in AXES if d != "+z"]
OTHER_BRANCH = [("arm7", "+z")]


def _outside_case(arm_name: str, direction: str):
    kin, q_min, q_max, q_start = ((KIN, Q_MIN, Q_MAX, Q_START) if arm_name == "james"
                                  else (ARM7, ARM7.q_min, ARM7.q_max, ARM7_START))
    u = np.array(AXES[direction], dtype=float)
    q0, target = just_outside(kin, q_min, q_max, q_start, u, 0.03)
    x_near, d_near = global_nearest(kin, q_min, q_max, target, q0)
    for _ in range(10):  # out of this posture's reach, but another one may reach it: further out until none does
        if d_near > 0.005:
            break
        target = target + 0.01 * u
        x_near, d_near = global_nearest(kin, q_min, q_max, target, q0)
    assert 0.005 < d_near < 0.05  # just outside: millimetres to a few centimetres
    tr = closed_loop(_static(target), 40.0, kin=kin, q0=q0, q_min=q_min, q_max=q_max)
    dist = np.linalg.norm(tr.x - target, axis=1)
    assert np.max(np.diff(dist)) < 1e-6  # never moves away from the target (m per tick)
    assert np.linalg.norm(tr.x[-1] - tr.x[-100]) < 1e-4  # settled (last second)
    return kin, q_min, q_max, target, tr, x_near


@pytest.mark.parametrize(("arm_name", "direction"), JUST_OUTSIDE)
def test_a_targetjust_outside_the_limits_ends_at_the_nearest_reachable_point(arm_name, direction):
    """The arm near the edge of its reach (the hand walked out along a ray from the start posture), the target
    3 cm beyond it (or farther, until no posture reaches it): the hand approaches without ever moving away and ends
    within 2 mm of the nearest reachable point (a bounded multi-start solve)."""
    *_, tr, x_near = _outside_case(arm_name, direction)
    assert np.linalg.norm(tr.x[-1] - x_near) < 2e-3  # (so also at most 2 mm farther from the target)


@pytest.mark.parametrize(("arm_name", "direction"), OTHER_BRANCH)
def test_a_target_whose_nearest_point_is_on_another_branch_settles_at_a_local_minimum(arm_name, direction):
    """The CLIK is a local method (docs/clik.md): where the nearest reachable point needs the shoulder on another
    branch it settles, without oscillating, near a local minimum: a bounded solve from its final posture gains less
    than 0.5 mm, and the global nearest point is centimetres away."""
    kin, q_min, q_max, target, tr, x_near = _outside_case(arm_name, direction)
    local = bounded_solve(kin, q_min, q_max, target, tr.q[-1])
    assert np.linalg.norm(tr.x[-1] - target) - math.sqrt(2.0 * local.cost) < 5e-4
    assert np.linalg.norm(tr.x[-1] - x_near) > 0.01


def test_after_an_unreachable_reference_a_reachable_one_is_reached_without_windup():
    far = np.array([0.0, 0.0, -0.8])
    goal = _reachable_goal()
    tr = closed_loop(lambda t: (far if t < 10.0 else goal, ZERO3), 25.0)
    np.testing.assert_array_equal(tr.integral[999], ZERO3)  # nothing wound up in 10 s at the workspace boundary
    # so the approach to the goal is the same as a fresh controller's from the same posture
    fresh = closed_loop(_static(goal), 15.0, q0=tr.q[1000])
    np.testing.assert_allclose(tr.x[1000:], fresh.x, atol=1e-12)
    err = np.linalg.norm(tr.x - goal, axis=1)[1000:]
    assert np.max(err[-500:]) < 1e-3
    # the PI's slow zero (τ_e = 30 s) leaves a small overshoot tail, far below 1 mm
    assert np.max(err[np.argmax(err < 1e-3):]) < 1e-3

