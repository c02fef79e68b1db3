"""Property tests of the CLIK + safety chain (issue 2): arbitrary q, references and periods -> safe commands."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from clik_helpers import Q_MAX, Q_MIN, QD_MAX, arm
from hypothesis import given, settings
from hypothesis import strategies as st

from jamesd.config import CLIKConfig, SafetyConfig
from jamesd.control.clik import CLIK
from jamesd.control.safety import FAULT_COMMAND, FAULT_DT, FAULT_Q, SafetyLayer

KIN = arm()
SAFETY = SafetyConfig()
CLIK_EXACT = CLIKConfig()
CLIK_DAMPED = CLIKConfig(null_projector="damped")
ROUNDING = 1e-12  # rad: q + qdot·dt is computed in floats; 1e-12 rad is ~1e-7 of one encoder tick


# Hypothesis draws one integer per example: its low 8 bits place the joints (2 bits each: inside the range,
# exactly at a limit, outside it, 1e-9 from a limit) and the rest seeds the generator of the numbers. Each draw
# through Hypothesis costs ~0.5-1 ms here, which 10 000 examples of ~30 floats each could not afford in CI.
cases = st.integers(0, 2**64 - 1)
QMIN, QMAX = Q_MIN.tolist(), Q_MAX.tolist()


def _joint_angles(rng: random.Random, placement: int) -> np.ndarray:
    q = []
    for i in range(4):
        kind = placement >> (2 * i) & 3
        lower = rng.random() < 0.5
        limit = QMIN[i] if lower else QMAX[i]
        outward = -1.0 if lower else 1.0
        if kind == 0:
            q.append(rng.uniform(QMIN[i], QMAX[i]))
        elif kind == 1:
            q.append(limit)
        elif kind == 2:
            q.append(limit + outward * rng.uniform(0.0, 0.7))  # up to 40 deg outside the range
        else:
            q.append(limit + rng.choice((-1e-9, 1e-9)))
    return np.array(q)


def _reference(rng: random.Random, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Near the hand, anywhere in the workspace or far outside it; velocities from zero to 5 m/s."""
    spread = rng.choice((0.001, 0.05, 0.5, 2.0))
    speed = rng.choice((0.0, 0.01, 0.2, 5.0))
    x_ref = x + np.array([rng.uniform(-spread, spread) for _ in range(3)])
    xd_ref = np.array([rng.uniform(-speed, speed) for _ in range(3)])
    return x_ref, xd_ref


def _period(rng: random.Random) -> float:
    """A loop period (5..20 ms), or the 50 ms position-streaming look-ahead."""
    return 0.05 if rng.random() < 0.1 else rng.uniform(0.005, 0.02)


def _check(q: np.ndarray, qdot: np.ndarray, dt: float) -> None:
    assert np.all(np.isfinite(qdot))
    assert np.max(np.abs(qdot)) <= QD_MAX * (1 + 1e-12)
    q_next = q + qdot * dt
    for i in range(4):
        if Q_MIN[i] <= q[i] <= Q_MAX[i]:
            assert Q_MIN[i] - ROUNDING <= q_next[i] <= Q_MAX[i] + ROUNDING, (i, q[i], qdot[i])
        elif q[i] > Q_MAX[i]:
            assert qdot[i] <= 0.0, (i, q[i], qdot[i])
        else:
            assert qdot[i] >= 0.0, (i, q[i], qdot[i])


@settings(max_examples=10_000, deadline=None, database=None)
@given(case=cases)
def test_chain_commands_are_finite_saturated_and_inside_the_limits(case):
    rng = random.Random(case >> 8)
    q = _joint_angles(rng, case & 255)
    x, J = KIN.fk_jac(q)
    x_ref, xd_ref = _reference(rng, x)
    dt = _period(rng)
    ticks = rng.randint(1, 3)
    use_bounds = rng.random() < 0.7
    clik = CLIK(CLIK_EXACT if rng.random() < 0.7 else CLIK_DAMPED, Q_MIN, Q_MAX)
    safety = SafetyLayer(SAFETY, Q_MIN, Q_MAX)
    saturated = False
    for _ in range(ticks):  # a few ticks on the same data: the integral and the anti-windup flag take part
        bounds = safety.bounds(q, dt) if use_bounds else None
        res = safety.apply(q, clik.step(x_ref, xd_ref, x, J, q, dt, saturated, bounds), dt)
        assert res.fault is None
        _check(q, res.qdot, dt)
        saturated = res.saturated
    assert np.all(np.abs(clik.integral) <= CLIK_EXACT.integral_limit_m)


bad_float = st.sampled_from([math.nan, math.inf, -math.inf])


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy reports the inf/NaN arithmetic it propagates
@settings(max_examples=1_000, deadline=None, database=None)
@given(case=cases, where=st.sampled_from(["q", "x_ref", "x", "J", "cmd", "dt"]), bad=bad_float)
def test_non_finite_input_stops_the_arm_and_never_raises(case, where, bad):
    rng = random.Random(case >> 8)
    q = _joint_angles(rng, case & 255)
    x, J = KIN.fk_jac(q)
    x_ref, _ = _reference(rng, x)
    dt = _period(rng)
    index = rng.randrange(12)
    clik = CLIK(CLIK_EXACT, Q_MIN, Q_MAX)
    safety = SafetyLayer(SAFETY, Q_MIN, Q_MAX)
    q_meas = q.copy()
    if where == "q":
        q_meas[index % 4] = bad
    elif where == "x_ref":
        x_ref = x_ref.copy()
        x_ref[index % 3] = bad
    elif where == "x":
        x[index % 3] = bad
    elif where == "J":
        J.flat[index] = bad
    elif where == "dt":
        dt = bad
    cmd = clik.step(x_ref, np.zeros(3), x, J, q_meas, dt, False, safety.bounds(q_meas, dt))
    if where == "cmd":
        cmd = cmd.copy()
        cmd[index % 4] = bad
    res = safety.apply(q_meas, cmd, dt)
    assert np.all(np.isfinite(clik.integral))
    assert np.all(np.isfinite(res.qdot))
    if res.fault is not None:
        assert np.all(res.qdot == 0.0) and res.saturated and res.scale == 0.0
        assert res.fault == {"q": FAULT_Q, "dt": FAULT_DT}.get(where, FAULT_COMMAND)
    else:
        # a NaN that did not reach the command (e.g. in a Jacobian entry the solution does not use) is harmless
        _check(q_meas, res.qdot, dt)
    if where in ("q", "dt", "cmd"):
        assert res.fault is not None
    assert safety.n_faults == (res.fault is not None)
