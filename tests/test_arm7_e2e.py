"""examples/arm7 end to end: a 7-joint arm on 4 boards through the Controller, the board driver and the emulator.

On the simulated clock (jamesd.sim, the same path as ``jamesd --virtual``): Cartesian targets around the start
posture are reached within the joint limits, every state carries the 7 joints, and the CAN log (decoded here from
the protocol facts) shows commands on the 7 used board channels only. One wall-clock run of the real CLI
(``jamesd --virtual --config examples/arm7/config.toml``) checks the state's joint count over Zenoh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from jamesd.config import load
from jamesd.control.kinematics import ArmKinematics
from jamesd.io.recorder import CAN_LOG
from jamesd.sim import Simulation
from tests.e2e_helpers import POSITION_MOVE, VELOCITY_MOVE, commands_to, read_can_log, start_daemon

ARM7 = Path(__file__).resolve().parents[1] / "examples" / "arm7" / "config.toml"
CFG = load(ARM7)
KIN = ArmKinematics(CFG.robot)
Q_START = np.radians(CFG.robot.start_q_deg)
# hand targets: the hand at postures 10-30 deg away from the start on every joint, inside the limits
TARGETS = [KIN.fk(Q_START + np.radians(d)) for d in ([15, 10, -10, -20, 10, 10, 5], [-20, 20, 20, 10, -10, -10, 0],
                                                    [10, -15, -25, -30, 0, 15, -5])]
REACH_TOL_M = 0.002
LIMIT_TOL_DEG = 0.05  # measured angles: encoder quantization and the servo's following error at a limit


def test_arm7_reaches_cartesian_targets_within_its_limits(tmp_path: Path) -> None:
    states: list[dict] = []
    with Simulation(CFG, record_dir=tmp_path / "rec") as sim:
        sim.run(0.5)
        start = sim.state
        assert start is not None and start["mode"] == "active"
        np.testing.assert_allclose(start["q"], CFG.robot.start_q_deg, atol=0.1)
        for k, target in enumerate(TARGETS):
            sim.target(tuple(target), seq=k)
            st = sim.run_until(lambda s: s["err"] is not None and s["err"] < REACH_TOL_M, timeout_s=15.0)
            np.testing.assert_allclose(KIN.fk(np.radians(st["q"])), target, atol=REACH_TOL_M)
            assert st["reachable"] is not False
            states = sim.states()  # decoded as they come (the link keeps only the newest messages)
    q_min, q_max = np.array(CFG.robot.q_min), np.array(CFG.robot.q_max)
    for s in states:
        assert len(s["q"]) == len(s["qd"]) == len(s["qd_cmd"]) == 7
        assert np.all(np.array(s["q"]) >= q_min - LIMIT_TOL_DEG) and np.all(np.array(s["q"]) <= q_max + LIMIT_TOL_DEG)
        assert np.all(np.abs(s["qd_cmd"]) <= CFG.safety.qd_max_deg_s + 1e-9)
    # through the driver: motion commands on each used channel of boards 1..4, none on board 4's free channel
    frames = read_can_log(tmp_path / "rec" / CAN_LOG)
    used = {(j.board, j.channel) for j in CFG.robot.joints}
    moved = set()
    for board in CFG.robot.boards:
        for code, axis, _, _ in commands_to(frames, board):
            if code in (POSITION_MOVE, VELOCITY_MOVE):
                assert (board, axis) in used, f"a motion command to board {board} axis {axis}, which has no joint"
                moved.add((board, axis))
    assert moved == used and (4, 1) not in used


def test_jamesd_virtual_runs_arm7_with_seven_joints_in_the_state() -> None:
    d = start_daemon("--config", str(ARM7), "--duration", "30")
    try:
        st = d.client.latest_state(2.0)
        assert st is not None and st["mode"] == "active"
        assert len(st["q"]) == len(st["qd"]) == len(st["qd_cmd"]) == 7
        assert st["q"] == pytest.approx(list(CFG.robot.start_q_deg), abs=0.5)
        rc, _ = d.terminate()
        assert rc == 0
    finally:
        d.close()
