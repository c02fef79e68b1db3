"""benchmarks/reach.py: the lower bound T_lb and its minimax IK on known cases, the metrics, and a tiny run."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("reach_bench", ROOT / "benchmarks" / "reach.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


bench = _bench()
ARM = bench.ARM
U = math.radians(25.0)


def test_t_lb_is_zero_when_the_hand_is_on_the_target():
    q0 = np.radians([30.0, -20.0, -30.0, 80.0])
    t_lb, qs = bench.minimax_ik(q0, ARM.fk(q0), np.random.default_rng(0))
    assert t_lb < 1e-6 and np.linalg.norm(ARM.fk(qs) - ARM.fk(q0)) < 1e-6


def test_t_lb_of_a_one_joint_move_is_at_most_that_move_and_is_attained():
    q0 = np.radians([30.0, -20.0, -30.0, 60.0])
    q_goal = q0 + np.radians([0.0, 0.0, 0.0, 20.0])  # the elbow alone: 0.8 s at 25 deg/s
    g = ARM.fk(q_goal)
    t_lb, qs = bench.minimax_ik(q0, g, np.random.default_rng(1), extra_starts=(q_goal,))
    assert t_lb <= math.radians(20.0) / U + 1e-9
    assert np.linalg.norm(ARM.fk(qs) - g) < 1e-6
    assert np.all(qs >= ARM.q_min - 1e-12) and np.all(qs <= ARM.q_max + 1e-12)
    assert np.max(np.abs(qs - q0)) / U == pytest.approx(t_lb, abs=1e-12)


def test_t_lb_is_below_every_other_ik_solution():
    rng = np.random.default_rng(2)
    for r in bench.sample_reaches(3, seed=5):
        t_lb, _ = bench.minimax_ik(r.q0, r.target, rng, extra_starts=(r.q_goal,))
        assert t_lb <= np.max(np.abs(r.q_goal - r.q0)) / U + 1e-9  # the drawn goal posture is one solution
        others = bench.ik_solutions(r.target, [rng.uniform(ARM.q_min, ARM.q_max) for _ in range(20)])
        assert others, "no IK solution from 20 random starts"
        for q in others:
            assert np.max(np.abs(q - r.q0)) / U >= t_lb - 1e-6


def test_reach_metrics_on_a_constructed_trace():
    t = np.arange(101) * bench.PERIOD_S
    target = np.array([0.1, 0.0, 0.0])
    x = np.zeros((101, 3))
    x[:, 0] = np.minimum(t, 0.5) * 0.2  # arrives at 0.5 s, within 1 cm from 0.45 s on
    qd = np.zeros((100, 4))
    qd[:, 0] = np.where(np.arange(100) < 50, 0.1, 0.0)
    qd[60:62, 1] = [0.05, -0.05]  # one sign change; below-threshold noise elsewhere is ignored
    qd[70:, 2] = 1e-4 * (-1.0) ** np.arange(30)
    tr = bench.Trace(t, np.zeros((101, 4)), qd, x, np.tile(target, (101, 1)))
    m = bench.reach_metrics(tr, target, T_lb=0.5)
    assert m["arrival_s"] == pytest.approx(0.45) and m["ratio"] == pytest.approx(0.9)
    assert m["final_error_mm"] == pytest.approx(0.0, abs=1e-12)
    assert m["path_ratio"] == pytest.approx(1.0)
    assert m["sign_changes"] == 1
    assert m["peak_qd_deg_s"][0] == pytest.approx(math.degrees(0.1))
    assert not m["violation_speed"] and not m["violation_limits"]
    x[-1, 0] = 0.0  # leaves again at the end: never arrived
    assert math.isinf(bench.reach_metrics(tr, target, 0.5)["arrival_s"])


def test_vision_holds_30_hz_samples_and_the_lissajous_has_the_issue_s_size():
    path = bench.lissajous(np.zeros(3))
    seen = bench.vision(path)
    assert np.array_equal(seen(0.05), path(1 / 30)) and np.array_equal(seen(0.0333), path(0.0))
    ts = np.arange(0, 60, 0.001)
    p = np.array([path(t) for t in ts])
    assert np.abs(p).max(axis=0) == pytest.approx([0.04, 0.04, 0.02], abs=1e-6)
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1).max() / 0.001
    assert 0.040 < speed < 0.050  # peak target speed ≈ 46 mm/s


def test_reach_benchmark_runs_and_writes_its_json(tmp_path):
    out = tmp_path / "reach.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "reach.py"), "--reaches", "2",
                        "--methods", "jamesd,ik,ruckig", "--track-seconds", "6", "--json", str(out)],
                       capture_output=True, text=True, timeout=300, check=False, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    res = doc["results"]
    assert set(res["summary"]) == {"jamesd", "ik", "ruckig"}
    assert res["loop"] == {"jamesd": "jamesd.sim", "ik": "jamesd.sim", "ruckig": "jamesd.sim"}  # every method
    assert all(x["path"] == "jamesd.sim" for rows in res["per_reach"].values() for x in rows)
    for name in ("jamesd", "ik"):
        s = res["summary"][name]
        assert s["n"] == 2 and s["arrived"] == 2 and s["violations"] == 0
    ruck = res["summary"]["ruckig"]
    assert ruck["arrived"] == 2 and 1.0 <= ruck["ratio_median"] < 1.6 and ruck["peak_qd_deg_s"] <= 25.0 + 1e-9
    assert set(res["tracking"]) == {"jamesd", "ik", "ruckig"}
    assert res["tracking"]["ruckig"]["rms_mm"] < 20.0
