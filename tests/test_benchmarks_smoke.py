"""The benchmarks run, in a tiny configuration, and write sound JSON (a smoke test, not a timing test)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


def _run(script: str, *args: str, json_path: Path | None = None, timeout: float = 180.0) -> tuple[str, dict]:
    cmd = [sys.executable, str(BENCH / script), *args]
    if json_path is not None:
        cmd += ["--json", str(json_path)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(json_path.read_text()) if json_path is not None else {}
    return r.stdout, doc


def _check_machine(doc: dict) -> None:
    m = doc["machine"]
    assert m["cores"] >= 1 and len(m["loadavg"]) == 3 and len(m["loadavg_after"]) == 3


def test_tick_runs_the_daemon_and_reports_every_phase(tmp_path):
    out, doc = _run("tick.py", "--ticks", "60", "--warmup", "10", "--no-rt", "--split", json_path=tmp_path / "t.json")
    _check_machine(doc)
    ph = doc["results"]["phases_us"]
    rows = ("read", "control", "kinematics", "plan", "clik", "safety", "reach", "write", "publish", "total")
    for name in rows:
        assert ph[name]["n"] == 60 and ph[name]["median"] >= 0.0, name
        assert ph[name]["median"] <= ph[name]["p99"] <= ph[name]["p99.9"] <= ph[name]["max"], name
    assert ph["total"]["max"] >= max(ph[n]["max"] for n in ("read", "control", "write", "publish"))
    assert ph["kinematics"]["median"] > 0 and ph["plan"]["median"] > 0  # the arm followed a target
    assert ph["control"]["median"] >= ph["clik"]["median"]
    info = doc["results"]["run"]
    assert info["driver_mode"] == "position" and info["planner_steps"] > 0
    assert "control" in out and "goal" in out
    split = {(r["phase"], r["call"].strip()): r for r in doc["results"]["split_us"]}
    for phase in ("read", "control", "write", "publish"):
        assert split[(phase, "phase (this run)")]["n"] == 60 and (phase, "the rest of the phase") in split
    for call in ("kinematics.fk_jac", "planner.step", "clik.step", "codec.decode", "bus send (python-can virtual)"):
        assert any(c == call and r["median"] > 0 for (_, c), r in split.items()), call
    assert ("write", "driver: encode VELOCITY_MOVE") not in split  # G1 boards: position streaming only


def test_tick_before_after_runs_both_checkouts_and_gives_ratios(tmp_path):
    out, doc = _run("tick.py", "--before", str(ROOT), "--ticks", "40", "--warmup", "10", "--periods", "10",
                    "--no-rt", json_path=tmp_path / "ba.json", timeout=300.0)
    _check_machine(doc)
    (rnd,) = doc["results"]["rounds"]
    assert rnd["period_ms"] == 10.0 and rnd["order"] == ["before", "after"]
    rows = {r["row"]: r for r in rnd["rows"]}
    tot = rows["total (whole tick)"]
    assert tot["before_median"] == rnd["before"]["results"]["phases_us"]["total"]["median"] > 0
    assert tot["ratio_median"] == pytest.approx(tot["after_median"] / tot["before_median"])
    # this checkout against itself: today's phases on both sides, compared like with like (no ≈ sums)
    assert not any(label.startswith("≈") for label in rows)
    assert rows["write + publish"]["before_median"] == pytest.approx(
        sum(rnd["before"]["results"]["phases_us"][n]["median"] for n in ("write", "publish")))
    assert rows["  clik"]["before_median"] == rnd["before"]["results"]["phases_us"]["clik"]["median"]
    assert "ratio" in out and "budget" in out


def test_latency_times_targets_from_a_zenoh_put_to_the_can_frames(tmp_path):
    out, doc = _run("latency.py", "--targets", "8", "--periods", "10", "--gap-ms", "30", "40", "--no-rt",
                    json_path=tmp_path / "lat.json")
    _check_machine(doc)
    (r,) = doc["results"]["periods"]
    assert r["period_ms"] == 10.0 and r["targets_sent"] == 8 and r["overruns"] >= 0
    assert r["targets_timed"] + r["superseded"] + r["not_seen"] == 8 and r["targets_timed"] >= 6
    lat, mu0 = r["target_to_can_us"], r["target_to_can_mu0_us"]
    assert lat["n"] == r["targets_timed"] and 0.0 < lat["median"] <= lat["max"]  # the frame after the put
    assert mu0["n"] >= 1 and mu0["median"] >= lat["median"]  # μ0 runs on a target in that tick or a later one
    assert r["zenoh_us"]["median"] > 0.0 and r["tick_work_us"]["median"] > r["emulator_in_tick_us"]["median"] > 0
    assert r["states_received"] > 20 and r["bad_states"] == 0
    assert r["state_age_us"]["median"] > 0.0  # received after it was made: the three processes' clocks agree
    assert r["state_age_since_wake_us"]["median"] > r["state_age_us"]["median"]
    assert "target → first command frame" in out and "one period + 1 ms" in out


def test_loop_measures_each_configuration_in_its_own_process(tmp_path):
    _, doc = _run("loop.py", "--seconds", "0.3", "--periods", "5", "20", "--modes", "plain",
                  json_path=tmp_path / "l.json")
    _check_machine(doc)
    configs = doc["results"]["configs"]
    assert [(c["period_ms"], c["ticks"]) for c in configs] == [(5.0, 60), (20.0, 15)]
    for c in configs:
        assert 0.0 <= c["median_us"] <= c["p99_us"] <= c["max_us"]
        assert c["lost_periods"] >= 0 and c["rt"] is None and c["work_median_us"] > 0


def test_loop_rt_setup_is_reported(tmp_path):
    _, doc = _run("loop.py", "--seconds", "0.1", "--periods", "10", "--modes", "rt", "--work", "idle",
                  json_path=tmp_path / "l.json")
    (c,) = doc["results"]["configs"]
    assert c["mode"] == "rt" and c["rt"]["gc_frozen"] is True
    assert c["rt"]["sched_fifo"] or c["rt"]["warnings"]  # done, or said why not


def test_busload_counts_the_frames_on_the_bus(tmp_path):
    _, doc = _run("busload.py", "--seconds", "0.2", "--periods", "10", "--configs", "0", "2",
                  json_path=tmp_path / "b.json")
    _check_machine(doc)
    rows = doc["results"]["rows"]
    assert [(r["firmware"], r["driver_mode"]) for r in rows] == [("g1", "position"), ("g2", "velocity")]
    for r in rows:
        assert r["commands_per_s"] == pytest.approx(400.0, rel=0.01)  # 4 joints at 100 Hz
        assert r["broadcasts_per_s"] > 0
        assert 47 <= r["bits_per_frame"] <= 135  # between an empty frame and a worst-case 8-byte one
        assert 0.05 < r["load"] < r["load_worst_stuffing"] < 0.40


def test_run_all_lists_and_runs_a_chosen_benchmark():
    r = subprocess.run([sys.executable, str(BENCH / "run_all.py"), "--list"], capture_output=True, text=True,
                       timeout=60, check=True)
    for name in ("tick", "latency", "loop", "busload", "kinematics", "clik_safety", "emulator", "soak"):
        assert name in r.stdout
    r = subprocess.run([sys.executable, str(BENCH / "run_all.py"), "--quick", "--only", "kinematics"],
                       capture_output=True, text=True, timeout=180, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "kinematics" in r.stdout and " ok " in r.stdout
