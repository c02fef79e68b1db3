"""``planner.kind`` through the whole simulated ``--virtual`` path: each kind reaches a still target, follows a
moving one, never commands beyond ±25 °/s, and its recording replays bit for bit."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from jamesd.config import Config, ConfigError, validate
from jamesd.control.kinematics import ArmKinematics
from jamesd.replay import EXIT_MATCH, main
from jamesd.sim import Simulation

CFG = Config()
KIN = ArmKinematics(CFG.robot)


def _cfg(kind: str) -> Config:
    return dataclasses.replace(CFG, planner=dataclasses.replace(CFG.planner, kind=kind))


def _hand(state: dict) -> np.ndarray:
    return np.asarray(state["x"], dtype=float)


@pytest.mark.parametrize(("kind", "tol_m"), [("cartesian", 0.002), ("ik", 0.001), ("joint", 0.012)])
def test_each_kind_reaches_a_still_target_and_replays_bit_for_bit(kind: str, tol_m: float, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "rec"
    q_goal = np.radians(CFG.robot.start_q_deg) + np.radians([15.0, 10.0, -10.0, -15.0])
    target = KIN.fk(q_goal)
    with Simulation(_cfg(kind), record_dir=rec) as sim:
        sim.run(0.3)
        sim.target(target.tolist(), seq=1, stamp=0.0)
        sim.run(4.0)
        states = sim.states()
    assert states[-1]["mode"] == "active"
    err = float(np.linalg.norm(_hand(states[-1]) - target))
    assert err < tol_m, f"{kind}: final hand error {err * 1e3:.2f} mm"
    qd = np.array([s["qd_cmd"] for s in states if s.get("qd_cmd") is not None])
    assert np.abs(qd).max() <= 25.0 + 1e-9  # deg/s
    capsys.readouterr()
    assert main([str(rec)]) == EXIT_MATCH, capsys.readouterr().out


@pytest.mark.parametrize(("kind", "tol_m"), [("cartesian", 0.0075), ("ik", 0.0015)])
def test_a_moving_target_is_followed_with_its_velocity(kind: str, tol_m: float) -> None:
    """A 30 Hz stamped target moving at 30 mm/s along y: the hand stays close (the tracker's velocity in ξ or as
    the goal posture's feed-forward). Measured: cartesian 6.0 mm median (31 mm without the target's velocity),
    ik 0.6 mm (2.5 mm without)."""
    centre = KIN.fk(np.radians(CFG.robot.start_q_deg) + np.radians([10.0, 10.0, 0.0, -20.0]))
    speed = 0.03
    errs = []
    with Simulation(_cfg(kind)) as sim:
        sim.run(0.3)
        t0 = sim.t
        sim.target(centre.tolist(), seq=1, stamp=0.0)
        sim.run(3.0)  # reach the start of the path
        n = 0
        while sim.t - t0 < 3.3 + 3.0:
            s = sim.t - t0 - 3.3
            p = centre + np.array([0.0, speed * s, 0.0])
            n += 1
            sim.target(p.tolist(), seq=n + 1, stamp=3.3 + s)
            sim.run(1.0 / 30.0)
            if s > 1.5:
                errs.append(float(np.linalg.norm(_hand(sim.state) - p)))
    assert float(np.median(errs)) < tol_m, f"{kind}: median {np.median(errs) * 1e3:.1f} mm"


def test_an_unknown_kind_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"planner\.kind"):
        validate(_cfg("neural"))
