"""Wake-up lateness of jamesd's fixed-rate loop clock at 5, 10 and 20 ms, with and without the real-time setup.

    python benchmarks/loop.py                      # 60 s per configuration (6 configurations: ≈ 6 min)
    python benchmarks/loop.py --seconds 5          # a quick look
    python benchmarks/loop.py --periods 5 --modes rt

Each configuration runs in its own fresh process (the real-time setup cannot be undone inside one): the daemon's
own clock (:class:`jamesd.loop.RateClock`: absolute deadlines with clock_nanosleep, skip-don't-burst) with, every
tick, the daemon's pure core — hand kinematics (Pinocchio), the receding-horizon planner with the packaged
weights, CLIK and the safety layer — on a kinematic arm (q integrated from the safe command) following a target
that jumps every 2 s, so that the tick has the daemon's cache and allocation footprint (``--work idle`` runs the
clock alone). "rt" is :func:`jamesd.loop.setup_realtime` (SCHED_FIFO at ``loop.rt_priority``, mlockall,
gc.freeze), exactly what the daemon calls after start-up; "plain" is SCHED_OTHER with the collector running.

Lateness = wake-up time − deadline (µs). Lost periods = deadlines skipped because a tick (or a late wake-up) ran
past the next one (the clock never runs ticks back to back). Goal at 5 ms with RT: median ≤ 100 µs, p99 ≤ 300 µs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import format_table, machine_info, machine_line, write_json

GOAL_MEDIAN_US = 100.0
GOAL_P99_US = 300.0


class CoreTick:
    """The daemon's pure per-tick core on a kinematic arm: fk_jac → planner.step → CLIK.step → safety.apply."""

    def __init__(self, period_s: float) -> None:
        from jamesd.config import Config
        from jamesd.control.clik import CLIK
        from jamesd.control.kinematics import ArmKinematics
        from jamesd.control.safety import SafetyLayer
        from jamesd.planner import network
        from jamesd.planner.rh import ReferencePlanner

        cfg = Config()
        self.dt = period_s
        self.kin = ArmKinematics(cfg.robot)
        q_min, q_max = np.asarray(self.kin.q_min), np.asarray(self.kin.q_max)
        self.clik = CLIK(cfg.clik, q_min, q_max)
        self.safety = SafetyLayer(cfg.safety, q_min, q_max)
        self.safety_dt = max(period_s, cfg.can.lookahead_s)
        self.planner = ReferencePlanner(network.load(network.DEFAULT_WEIGHTS, period_s), period_s,
                                        cfg.planner.resync_distance_m)
        self.q = np.radians(np.asarray(cfg.robot.start_q_deg, dtype=float))
        x0 = np.array(self.kin.fk(self.q))
        self.targets = [x0 + d for d in (np.array([0.05, 0.05, 0.05]), np.array([-0.03, 0.06, -0.02]),
                                         np.array([0.04, -0.02, 0.08]))]
        self.planner.reset(x0)
        self.clik.reset()
        self.every = max(1, round(2.0 / period_s))
        self.n = 0
        self.saturated = False

    def __call__(self) -> None:
        """One tick of the core (the target changes every 2 s)."""
        q = self.q
        x, J = self.kin.fk_jac(q)
        target = self.targets[(self.n // self.every) % len(self.targets)]
        x_ref, xd_ref = self.planner.step(target, x)
        qdot = self.clik.step(x_ref, xd_ref, x, J, q, self.dt, self.saturated)
        res = self.safety.apply(q, qdot, self.safety_dt)
        self.saturated = res.saturated
        q += res.qdot * self.dt
        self.n += 1


def child(period_ms: float, seconds: float, rt: bool, work: str) -> dict[str, Any]:
    """Run one configuration in this process; returns its statistics (µs)."""
    from jamesd.config import LoopConfig
    from jamesd.loop import LoopStats, RateClock, setup_realtime

    period_s = period_ms * 1e-3
    n_ticks = max(1, round(seconds / period_s))
    body = CoreTick(period_s) if work == "core" else (lambda: None)
    for _ in range(50):  # warm up the tick's code paths before timing
        body()
    np.percentile(np.zeros(3), 50.0)
    report = setup_realtime(LoopConfig().rt_priority) if rt else None
    stats = LoopStats(capacity=n_ticks + 1)
    clock = RateClock(period_s, stats=stats, warn_interval_s=3600.0)
    clock.start()
    for _ in range(n_ticks):
        clock.wait()
        body()
        clock.mark(0)
        clock.end_tick()
    late = stats.late_us[:stats.count]
    work_us = stats.phase_us[:stats.count, 0]
    p50, p99, p999 = np.percentile(late, (50.0, 99.0, 99.9))
    return {
        "period_ms": period_ms, "mode": "rt" if rt else "plain", "work": work, "seconds": seconds,
        "ticks": int(stats.count), "median_us": float(p50), "p99_us": float(p99), "p99.9_us": float(p999),
        "max_us": float(late.max()), "overruns": int(stats.overruns), "lost_periods": int(stats.skipped),
        "work_median_us": float(np.median(work_us)),
        "rt": None if report is None else {"sched_fifo": report.sched_fifo, "mlockall": report.mlockall,
                                           "gc_frozen": report.gc_frozen, "warnings": report.warnings},
    }


def run_config(period_ms: float, seconds: float, mode: str, work: str) -> dict[str, Any]:
    """Run one configuration in a fresh Python process; returns its statistics."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--period-ms", str(period_ms),
           "--seconds", str(seconds), "--work", work] + (["--rt"] if mode == "rt" else [])
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 3 + 120, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"loop benchmark child failed ({' '.join(cmd)}):\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Entry point: run every (mode, period) configuration, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds per configuration (default 60)")
    ap.add_argument("--periods", type=float, nargs="+", default=[5.0, 10.0, 20.0], help="periods, ms")
    ap.add_argument("--modes", nargs="+", choices=("rt", "plain"), default=["rt", "plain"])
    ap.add_argument("--work", choices=("core", "idle"), default="core",
                    help="per-tick work: the daemon's pure core (default) or none")
    ap.add_argument("--json", metavar="PATH", help="result file (default benchmarks/results/loop.json)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--period-ms", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--rt", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error("--seconds must be > 0")
    if args.child:
        print(json.dumps(child(args.period_ms, args.seconds, args.rt, args.work)))
        return 0
    machine = machine_info()
    results = []
    for mode in args.modes:
        for p in args.periods:
            results.append(run_config(p, args.seconds, mode, args.work))
    rows = []
    for r in results:
        rt = r["rt"]
        setup = "-" if rt is None else "+".join(k for k in ("sched_fifo", "mlockall", "gc_frozen") if rt[k]) or "none"
        rows.append((f"{r['period_ms']:g} ms {r['mode']}", r["ticks"], r["median_us"], r["p99_us"], r["p99.9_us"],
                     r["max_us"], r["lost_periods"], r["work_median_us"], setup))
    print(f"Wake lateness of jamesd.loop.RateClock, {args.seconds:g} s per configuration, work: {args.work} (µs)")
    print(format_table(("period / setup", "ticks", "median", "p99", "p99.9", "max", "lost", "work med", "RT setup"),
                       rows))
    for r in results:
        if r["mode"] == "rt" and r["period_ms"] == 5.0:
            ok = r["median_us"] <= GOAL_MEDIAN_US and r["p99_us"] <= GOAL_P99_US
            print(f"goal at 5 ms with RT (median ≤ {GOAL_MEDIAN_US:g} µs, p99 ≤ {GOAL_P99_US:g} µs): "
                  f"{'met' if ok else 'NOT met'} (median {r['median_us']:.0f}, p99 {r['p99_us']:.0f})")
    print(machine_line(machine))
    path = write_json("loop", {"seconds": args.seconds, "work": args.work, "configs": results}, args.json, machine)
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
