"""Cost per call of the CLIK, the safety layer and the reachability check; prints a table.

    python benchmarks/clik_safety.py [--calls N] [--repeats R] [--before REV]

Each row is the median over R repeats of the mean time of N calls, in µs, as thread CPU time (what the call
costs this process; the machine is shared, and time other processes hold the core is left out) and as wall time
(median and 90th percentile), cycling through 64 random configurations inside the joint limits with references
1 cm from the hand. "chain" is what the
controller does per tick after the kinematics: ``SafetyLayer.bounds`` + ``CLIK.step`` + ``SafetyLayer.apply``.
Rows for James's 4 joints and for a 7-joint arm (examples/arm7, when its configuration loads).

``--before REV`` also times jamesd/control/clik.py and safety.py as they were at git revision REV (loaded from
``git show``, e.g. 119fc82, the last one with the float twins), same calls, same data, interleaved in the same
run: the before/after ratio is the one to read, the machine being shared.

The reachability rows time ``ReachabilityCheck.update`` with a new far target every call (a restart and the whole
budget of kinematics evaluations: the worst case per tick), following a slowly moving target once decided, and on
a still target once decided. A pure-Python calibration loop is printed too: this machine's speed (and load)
scales every number.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jamesd.config import CLIKConfig, Config, SafetyConfig, load
from jamesd.control.clik import CLIK
from jamesd.control.ik import ReachabilityCheck
from jamesd.control.kinematics import ArmKinematics
from jamesd.control.safety import SafetyLayer

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01


def _time(fn: Callable[[int], object], calls: int, repeats: int) -> tuple[float, float, float]:
    """(thread CPU median, wall median, wall p90) in µs per call."""
    cpu, wall = [], []
    for _ in range(repeats):
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        for i in range(calls):
            fn(i)
        wall.append((time.perf_counter_ns() - t0) / calls / 1e3)
        cpu.append((time.thread_time_ns() - c0) / calls / 1e3)
    wall.sort()
    return statistics.median(cpu), statistics.median(wall), wall[min(len(wall) - 1, int(0.9 * len(wall)))]


def _module_at(rev: str, path: str) -> types.ModuleType:
    """``path`` of this repository as it was at git revision ``rev``, imported under a name of its own."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], capture_output=True, text=True,
                         check=True).stdout
    name = f"_before_{Path(path).stem}"
    mod = types.ModuleType(name)
    sys.modules[name] = mod  # dataclasses look their module up
    exec(compile(src, f"{rev}:{path}", "exec"), mod.__dict__)  # our own history, not fetched code
    return mod


def _arm_rows(label: str, cfg: Config, kin: ArmKinematics, clik_cls: type, safety_cls: type
              ) -> list[tuple[str, Callable[[int], object]]]:
    q_min, q_max = np.radians(cfg.robot.q_min), np.radians(cfg.robot.q_max)
    n = len(q_min)
    rng = np.random.default_rng(0)
    data, near_limit = [], []
    for _ in range(64):
        q = rng.uniform(q_min, q_max)
        x, J = kin.fk_jac(q)
        data.append((q, x, J, x + rng.uniform(-0.01, 0.01, 3), np.zeros(3)))
        q2 = q.copy()
        q2[n - 1] = q_min[n - 1]  # the last joint at its limit, pushed outward: the hold-and-resolve runs
        x2, J2 = kin.fk_jac(q2)
        near_limit.append((q2, x2, J2, x2 + J2[:, n - 1] * -0.05, np.zeros(3)))
    clik = clik_cls(CLIKConfig(), q_min, q_max)
    safety = safety_cls(SafetyConfig(), q_min, q_max)
    cmd = [clik.step(d[3], d[4], d[1], d[2], d[0], DT).copy() for d in data]

    def step(i: int) -> object:
        q, x, J, xr, xd = data[i & 63]
        return clik.step(xr, xd, x, J, q, DT)

    def step_bounds(i: int) -> object:
        q, x, J, xr, xd = data[i & 63]
        return clik.step(xr, xd, x, J, q, DT, False, safety.bounds(q, DT))

    def step_held(i: int) -> object:
        q, x, J, xr, xd = near_limit[i & 63]
        return clik.step(xr, xd, x, J, q, DT, False, safety.bounds(q, DT))

    def apply(i: int) -> object:
        return safety.apply(data[i & 63][0], cmd[i & 63], DT)

    def chain(i: int) -> object:
        q, x, J, xr, xd = data[i & 63]
        return safety.apply(q, clik.step(xr, xd, x, J, q, DT, False, safety.bounds(q, DT)), DT).saturated

    return [(f"{label} CLIK.step (no bounds)", step), (f"{label} CLIK.step + bounds, none held", step_bounds),
            (f"{label} CLIK.step + bounds, one joint held", step_held), (f"{label} SafetyLayer.apply", apply),
            (f"{label} chain: bounds + step + apply", chain)]


def _reach_rows(label: str, cfg: Config, kin: ArmKinematics) -> list[tuple[str, Callable[[int], object]]]:
    q_min, q_max = np.radians(cfg.robot.q_min), np.radians(cfg.robot.q_max)
    q_now = np.radians(cfg.robot.start_q_deg)
    searching = ReachabilityCheck(kin, q_min, q_max)
    far = np.array([0.0, 0.0, -0.8])  # twice James's reach: every seed runs to its end
    jumps = [far * (1.0 + 0.05 * (k % 2)) for k in range(2)]  # 4 cm apart: a new search every call

    def search(i: int) -> object:
        return searching.update(jumps[i & 1], q_now)

    following = ReachabilityCheck(kin, q_min, q_max)
    x0 = kin.fk(q_now)
    while following.update(x0, q_now) is None or following.searching:
        pass

    def follow(i: int) -> object:  # a target moving 0.1 mm per tick around a 2 cm circle
        a = 0.005 * i
        return following.update(x0 + 0.01 * np.array([np.cos(a) - 1.0, np.sin(a), 0.0]), q_now)

    still = ReachabilityCheck(kin, q_min, q_max)
    while still.update(x0, q_now) is None or still.searching:
        pass

    def hold(i: int) -> object:
        return still.update(x0, q_now)

    return [(f"{label} ReachabilityCheck.update, new target each call", search),
            (f"{label} ReachabilityCheck.update, following a moving target", follow),
            (f"{label} ReachabilityCheck.update, decided, target still", hold)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--before", metavar="REV", help="also time clik.py/safety.py of this git revision")
    args = ap.parse_args(argv)

    james = Config()
    kin = ArmKinematics(james.robot)
    rows = _arm_rows("James", james, kin, CLIK, SafetyLayer)
    if args.before:
        clik_old = _module_at(args.before, "jamesd/control/clik.py")
        safety_old = _module_at(args.before, "jamesd/control/safety.py")
        before = _arm_rows(f"James @{args.before}", james, kin, clik_old.CLIK, safety_old.SafetyLayer)
        rows = [r for pair in zip(rows, before, strict=True) for r in pair]  # interleaved: same conditions
    rows += _reach_rows("James", james, kin)
    arm7_cfg = ROOT / "examples" / "arm7" / "config.toml"
    if arm7_cfg.exists():
        cfg7 = load(arm7_cfg)
        kin7 = ArmKinematics(cfg7.robot)
        rows += _arm_rows("arm7", cfg7, kin7, CLIK, SafetyLayer) + _reach_rows("arm7", cfg7, kin7)

    def calib(i: int) -> float:
        s = 0.0
        for k in range(100):
            s += k * 0.5
        return s

    rows.append(("calibration: 100-iteration Python loop", calib))
    width = max(len(name) for name, _ in rows) + 2
    print(f"{'':{width}s} {'CPU µs':>8s} {'wall µs':>8s} {'wall p90':>9s}")
    results = {}
    for name, fn in rows:
        cpu, med, p90 = _time(fn, args.calls, args.repeats)
        results[name] = cpu
        print(f"{name:{width}s} {cpu:8.2f} {med:8.2f} {p90:9.2f}", flush=True)
    if args.before:
        print()
        for name in results:
            old = name.replace("James ", f"James @{args.before} ", 1)
            if name.startswith("James ") and old in results and old != name:
                print(f"{name}: {results[name] / results[old]:.2f}x the CPU time @{args.before}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
