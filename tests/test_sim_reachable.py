"""The state's ``reachable`` through the whole ``jamesd --virtual`` path on simulated time (jamesd.sim): a target
that some posture inside the configured joint limits reaches says true; a target just outside Table I (the hand
walked out of the workspace along a ray from the start posture, the target 3 cm beyond) says false, and the hand
ends within 2 mm of the nearest reachable point (an independent bounded multi-start least-squares solve)."""

from __future__ import annotations

import numpy as np
import pytest
from clik_helpers import Q_MAX, Q_MIN, Q_START, arm, global_nearest, just_outside

from jamesd.sim import Simulation
from tests.sim_helpers import config

KIN = arm()
REACHABLE = KIN.fk(np.radians([40.0, 10.0, -10.0, 45.0]))


def _follow(sim: Simulation, target: np.ndarray, seconds: float) -> list[dict]:
    sim.target(target, seq=1)
    sim.run(seconds)
    return [st for st in sim.states() if st["target_seq"] == 1]


def test_a_reachable_target_is_reached_and_says_reachable() -> None:
    with Simulation(config()) as sim:
        sim.run(0.3)
        assert sim.state["reachable"] is None  # no target yet
        states = _follow(sim, REACHABLE, 8.0)
    assert states[-1]["err"] < 1e-3
    assert {st["reachable"] for st in states} == {True}  # never said false on the way
    assert {st["result"] for st in states[-50:]} <= {"ok", "limited"}


@pytest.mark.parametrize("direction", [(0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)])
def test_a_target_just_outside_the_limits_ends_at_the_nearest_point_and_says_unreachable(direction) -> None:
    u = np.array(direction)
    _, target = just_outside(KIN, Q_MIN, Q_MAX, Q_START, u, 0.03)
    x_near, d_near = global_nearest(KIN, Q_MIN, Q_MAX, target, Q_START)
    assert 0.005 < d_near < 0.05  # just outside: millimetres to a few centimetres
    with Simulation(config()) as sim:
        sim.run(0.3)
        states = _follow(sim, target, 15.0)
    x_end = np.array(states[-1]["x"])
    assert np.linalg.norm(x_end - x_near) < 2e-3
    assert states[-1]["reachable"] is False
    assert states[-1]["result"] == "unreachable"
    assert states[-1]["err"] > d_near - 2e-3
    # every command inside the configured limits on the way (the recorded commanded posture)
    q_cmd = np.radians(np.array([st["q_cmd"] for st in states]))
    assert np.all(q_cmd >= Q_MIN - 1e-9) and np.all(q_cmd <= Q_MAX + 1e-9)
