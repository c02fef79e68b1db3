"""Compute time of one jamesd tick, by phase: the daemon's own tick on the emulated arm, emulator cost excluded.

    python benchmarks/tick.py                     # 20000 ticks at 10 ms, G1 position streaming
    python benchmarks/tick.py --ticks 3000 --period-ms 5 --firmware g2

What runs is ``jamesd --virtual``'s daemon, controller, driver and frames on the simulated-time harness
(:mod:`jamesd.sim`, through benchmarks/rig.py): between ticks the emulator runs up to the next deadline and the
target schedule (a new reachable target every 2 s) is offered to the daemon's link. The emulator's cost therefore
falls between ticks, as the real boards' does on the robot; every microsecond of the tick is the daemon's code.
The arm follows a target on every measured tick (planner, CLIK and safety run each time).

Rows (µs per tick, median / p99 / p99.9 / max):

* read — the loop's read phase: drain and decode every CAN frame (driver.poll), the feedback watchdogs, poll the
  link's target and command inboxes;
* control — ``Controller.update``, and inside it (the controller's own stopwatch) kinematics (Pinocchio FK +
  Jacobian), plan (one forward pass of μ0 every planner step, ZOH integration), clik (CLIK with the safety
  layer's velocity intervals), safety (limit clamp, saturation, joint reference), reach (the reachability check);
* write — protocol encode and bus send of the joint commands;
* publish — state fill, pack, publish, the observers;
* total — the sum of the loop's four phases (the whole tick);
* of which bus recv / bus send — the time inside the CAN bus object's recv and send calls (python-can's
  ``virtual`` bus deep-copies each frame per receiver and goes through a ``queue.Queue``; SocketCAN costs one
  system call per frame instead), from a second identical run with timing wrappers (marked ``*``);
* total without bus I/O — the tick minus those two: the daemon's own compute.

``--split`` adds a third run with timing wrappers around the calls inside each phase (the driver's frame
handling and watchdogs, the controller's components, the encoders, the state fill and pack) and prints, per
phase, each call and "the rest of the phase" (the code between them): where the tick's time goes.

By default the run uses the daemon's real-time setup (SCHED_FIFO, mlockall, gc.freeze); ``--no-rt`` without it.

Before/after: ``--before CHECKOUT`` runs another checkout's own ``benchmarks/tick.py`` (with its ``.venv`` when it
has one, so that it imports its own jamesd) and this one, each in a fresh process, one after the other for each
period of ``--periods`` and ``--rounds`` times (the order alternating from round to round, so a drifting machine
load falls on both), then prints the medians, p99.9 and ratios of each round and writes them as JSON (default
benchmarks/results/tick_before_after.json)::

    git worktree add /tmp/before 6cea93c && python -m venv --system-site-packages /tmp/before/.venv \
        && /tmp/before/.venv/bin/pip install --no-deps -e /tmp/before
    python benchmarks/tick.py --before /tmp/before --periods 10 5 --rounds 2

The rows compared are today's (total, bus recv, bus send, total without bus I/O, each loop phase and the
controller's phases) where the other version prints them too and, for a version whose phases were cut differently
(before 6cea93c), their nearest sums (marked ≈): ``decode`` + ``checks`` (the feedback watchdogs) for today's
``read``; ``kinematics`` + ``planner`` + ``CLIK+safety`` for ``control``; ``encode`` (which also held the joint
reference and the state fill) + ``publish`` for ``write`` + ``publish``.

Budget: whole tick median ≤ 400 µs and p99.9 ≤ 1 ms at 10 ms on the 2-core VM (the verdict is printed).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import format_table, machine_info, machine_line, stats_us, write_json
from rig import SimulatedRun, bench_config, timer_overhead_ns, timing_wrapper

from jamesd.config import PLANNER_KINDS
from jamesd.control.controller import CONTROL_PHASES

GOAL_MEDIAN_US = 400.0
GOAL_P999_US = 1000.0
ROWS = ("read", "control", *(f"  {p}" for p in CONTROL_PHASES), "write", "publish", "total",
        "of which bus recv", "of which bus send", "total without bus I/O")
#: Rows from the instrumented run (the others come from the run without timing wrappers).
SPLIT_ROWS = ("of which bus recv", "of which bus send", "total without bus I/O")


def _run(ticks: int, period_ms: float, firmware: str, warmup: int, rt: bool, instrument: bool,
         kind: str | None = None) -> SimulatedRun:
    return SimulatedRun(bench_config(period_ms, planner_kind=kind), firmware=firmware, ticks=ticks + warmup,
                        warmup_ticks=warmup, sniff=False, instrument=instrument, realtime=rt).run()


def measure(ticks: int, period_ms: float, firmware: str, warmup: int, rt: bool,
            kind: str | None = None) -> dict[str, dict[str, float]]:
    """Run the daemon twice for ``ticks`` ticks in simulated time; per-phase statistics (µs).

    The phases and the total come from a run with only the loop's and the controller's own phase marks; the time
    inside the CAN bus object comes from a second, identical run with timing wrappers around its recv/send (each
    wrapper adds :func:`rig.timer_overhead_ns`, so that run's "total without bus I/O" errs on the high side).
    """
    plain = _run(ticks, period_ms, firmware, warmup, rt, instrument=False, kind=kind)
    timed = _run(ticks, period_ms, firmware, warmup, rt, instrument=True, kind=kind)
    a, b = plain.phase_samples(), timed.phase_samples()
    samples = {name: a[name] for name in ("read", "control", "write", "publish", "total")}
    samples.update({f"  {p}": a[p] for p in CONTROL_PHASES})
    samples.update({"of which bus recv": b["bus_recv"], "of which bus send": b["bus_send"],
                    "total without bus I/O": b["total"] - b["bus_recv"] - b["bus_send"]})
    out = {name.strip(): stats_us(samples[name]) for name in ROWS}
    ctl = plain.sim.controller
    out["_run"] = {"overruns": plain.stats.overruns + timed.stats.overruns,
                   "skipped": plain.stats.skipped + timed.stats.skipped,
                   "planner_steps": ctl.planner.planner_steps, "saturated_ticks": ctl.safety.n_saturated,
                   "driver_mode": plain.sim.plant.driver.mode, "timer_overhead_us": timer_overhead_ns() * 1e-3}
    return out


#: ``--split``: (phase, label, path of the object from the SimulatedRun, method, nested in the row above).
SPLIT_SITES: tuple[tuple[str, str, str, str, bool], ...] = (
    ("read", "bus recv (python-can virtual)", "sim.plant.can_bus", "recv", False),
    ("read", "driver: decode + take every frame", "sim.plant.driver", "_handle", False),
    ("read", "codec.decode", "sim.plant.driver.codec", "decode", True),
    ("read", "driver: stall watchdog", "sim.plant.driver", "_watch_stall", False),
    ("read", "plant: feedback watchdogs", "sim.plant", "_watchdog", False),
    ("read", "link: target poll", "daemon.link.target", "poll", False),
    ("control", "kinematics.fk_jac", "sim.controller.kin", "fk_jac", False),
    ("control", "planner.step", "sim.controller.planner", "step", False),
    ("control", "safety.bounds", "sim.controller.safety", "bounds", False),
    ("control", "clik.step", "sim.controller.clik", "step", False),
    ("control", "safety.apply", "sim.controller.safety", "apply", False),
    ("write", "driver: encode POSITION_MOVE", "sim.plant.driver", "_position_moves", False),
    ("write", "driver: encode VELOCITY_MOVE", "sim.plant.driver", "_velocity_moves", False),
    ("write", "bus send (python-can virtual)", "sim.plant.can_bus", "send", False),
    ("publish", "daemon: state fill", "daemon", "_fill_state", False),
    ("publish", "state pack (msgpack)", "daemon.enc", "pack", False),
    ("publish", "link: state publish", "daemon.link.state", "publish", False),
)


def split(ticks: int, period_ms: float, firmware: str, warmup: int, rt: bool,
          kind: str | None = None) -> list[dict[str, Any]]:
    """``--split``: a third run with timing wrappers around the calls inside each phase (:data:`SPLIT_SITES`).

    Each row: the phase, the call, its per-tick time (µs stats) and, per phase, "the rest" (the phase minus its
    listed calls, nested ones not counted twice). The wrappers' own cost is included (it errs high); a method
    this version does not have is left out.
    """
    run = SimulatedRun(bench_config(period_ms, planner_kind=kind), firmware=firmware, ticks=ticks + warmup,
                       warmup_ticks=warmup, sniff=False, instrument=False, realtime=rt)
    stats = run.daemon.clock.stats
    found: list[tuple[str, str, bool, list[int]]] = []
    for phase, label, path, attr, nested in SPLIT_SITES:
        obj: Any = run
        for part in path.split("."):
            obj = getattr(obj, part)
        if not callable(getattr(obj, attr, None)):
            continue
        out = [0] * (ticks + warmup + 8)
        setattr(obj, attr, timing_wrapper(getattr(obj, attr), out, stats))
        found.append((phase, label, nested, out))
    run.run()
    ph = run.phase_samples()
    n = len(ph["total"])
    w = min(stats.count, ticks + warmup) - n
    rows: list[dict[str, Any]] = []
    for phase in ("read", "control", "write", "publish"):
        rest = ph[phase].copy()
        for p, label, nested, out in found:
            if p != phase:
                continue
            t = np.asarray(out[w:w + n], dtype=float) * 1e-3
            if not t.any():  # not called in this configuration (e.g. VELOCITY_MOVE in position mode)
                continue
            if not nested:
                rest -= t
            rows.append({"phase": phase, "call": ("  " if nested else "") + label, **stats_us(t)})
        rows.append({"phase": phase, "call": "the rest of the phase", **stats_us(rest)})
        rows.append({"phase": phase, "call": "phase (this run)", **stats_us(ph[phase])})
    return rows


#: (label, rows of a version before 6cea93c's restructuring, rows today) summed by median. A version with today's
#: phases is compared phase by phase (its own rows of the same names); one cut differently (before 6cea93c) by the
#: nearest sums of its rows, marked ≈ with the rows summed.
COMPARED: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("total (whole tick)", ("total",), ("total",)),
    ("total without bus I/O *", ("total without bus I/O",), ("total without bus I/O",)),
    ("of which bus recv *", ("of which bus recv",), ("of which bus recv",)),
    ("of which bus send *", ("of which bus send",), ("of which bus send",)),
    ("read", ("decode", "checks"), ("read",)),
    ("control", ("kinematics", "planner", "CLIK+safety"), ("control",)),
    *((f"  {p}", (), (p,)) for p in CONTROL_PHASES),
    ("write + publish", ("encode", "publish"), ("write", "publish")),
    ("  write", (), ("write",)),
    ("  publish", (), ("publish",)),
)


def _python_of(checkout: Path) -> str:
    venv = checkout / ".venv" / "bin" / "python"
    return str(venv) if venv.is_file() else sys.executable


def _run_tick_script(checkout: Path, ticks: int, period_ms: float, firmware: str, warmup: int,
                     rt: bool) -> dict[str, Any]:
    """``checkout``'s benchmarks/tick.py in a fresh process (its own venv); its JSON document."""
    with tempfile.TemporaryDirectory(prefix="jamesd-tick-") as tmp:
        out = Path(tmp) / "tick.json"
        cmd = [_python_of(checkout), str(checkout / "benchmarks" / "tick.py"), "--ticks", str(ticks),
               "--period-ms", f"{period_ms:g}", "--firmware", firmware, "--warmup", str(warmup),
               "--json", str(out), *([] if rt else ["--no-rt"])]
        r = subprocess.run(cmd, cwd=checkout, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stdout}{r.stderr}")
        return json.loads(out.read_text(encoding="utf-8"))  # type: ignore[no-any-return]


def _sum(phases: dict[str, dict[str, float]], names: tuple[str, ...], key: str) -> float:
    return float(sum(phases[n][key] for n in names))


def before_after(before: Path, args: argparse.Namespace) -> int:
    """``--before``: both versions interleaved; prints each round's comparison, writes the JSON."""
    machine = machine_info()
    here = Path(__file__).resolve().parents[1]
    rounds = []
    for k in range(args.rounds):
        for p in args.periods:
            sides = [("before", before), ("after", here)]
            docs = {name: _run_tick_script(tree, args.ticks, p, args.firmware, args.warmup, not args.no_rt)
                    for name, tree in (sides if k % 2 == 0 else sides[::-1])}
            b, a = docs["before"]["results"]["phases_us"], docs["after"]["results"]["phases_us"]
            rows = []
            for label, old, new in COMPARED:
                if all(n in b for n in new):  # today's phases: like with like
                    rows_before = new
                elif old and all(n in b for n in old):
                    rows_before, label = old, f"≈ {label} ({' + '.join(old)})"
                else:  # a row the other version does not have
                    continue
                row: dict[str, Any] = {"row": label}
                for key in ("median", "p99.9"):
                    row[f"before_{key}"] = _sum(b, rows_before, key)
                    row[f"after_{key}"] = _sum(a, new, key)
                    row[f"ratio_{key}"] = (row[f"after_{key}"] / row[f"before_{key}"] if row[f"before_{key}"] > 0
                                           else math.nan)
                rows.append(row)
            rounds.append({"round": k + 1, "period_ms": p, "order": [n for n, _ in (sides if k % 2 == 0
                                                                                   else sides[::-1])],
                           "loadavg": {n: docs[n]["machine"]["loadavg"] for n in docs},
                           "rows": rows, "before": docs["before"], "after": docs["after"]})
            print(f"round {k + 1}, {p:g} ms, {args.ticks} ticks each ({' then '.join(rounds[-1]['order'])}; "
                  f"load average {docs['before']['machine']['loadavg'][0]:.2f} / "
                  f"{docs['after']['machine']['loadavg'][0]:.2f} at the start of before / after):")
            print(format_table(("row (µs)", "before median", "after median", "ratio", "before p99.9",
                                "after p99.9", "ratio"),
                               [(r["row"], r["before_median"], r["after_median"], f"{r['ratio_median']:.2f}",
                                 r["before_p99.9"], r["after_p99.9"], f"{r['ratio_p99.9']:.2f}") for r in rows]))
            tot = rows[0]
            ok = tot["after_median"] <= GOAL_MEDIAN_US and tot["after_p99.9"] <= GOAL_P999_US
            print(f"budget (whole tick median ≤ {GOAL_MEDIAN_US:g} µs, p99.9 ≤ {GOAL_P999_US:g} µs) after: "
                  f"{'met' if ok else 'NOT met'}\n")
    print(f"before: {before}; after: {here}")
    print(machine_line(machine))
    path = write_json("tick_before_after", {"before": str(before), "ticks": args.ticks, "firmware": args.firmware,
                                            "realtime": not args.no_rt, "rounds": rounds},
                      args.json or Path(__file__).resolve().parent / "results" / "tick_before_after.json", machine)
    print(f"results: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: run, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000, help="measured ticks (default 20000)")
    ap.add_argument("--warmup", type=int, default=200, help="ticks excluded at the start (default 200)")
    ap.add_argument("--period-ms", type=float, default=10.0, help="loop period, ms (default 10)")
    ap.add_argument("--firmware", choices=("g1", "g2"), default="g1", help="emulated boards (default g1)")
    ap.add_argument("--no-rt", action="store_true", help="without the daemon's real-time setup")
    ap.add_argument("--planner", choices=PLANNER_KINDS, help="[planner] kind (default: the configuration's default)")
    ap.add_argument("--json", metavar="PATH", help="result file (default benchmarks/results/tick.json)")
    ap.add_argument("--split", action="store_true",
                    help="a third run timing the calls inside each phase (where the tick's time goes)")
    ap.add_argument("--before", metavar="CHECKOUT", help="compare with that checkout's tick benchmark (see above)")
    ap.add_argument("--periods", type=float, nargs="+", default=[10.0, 5.0],
                    help="with --before: loop periods, ms (default 10 5)")
    ap.add_argument("--rounds", type=int, default=1, help="with --before: rounds of both versions (default 1)")
    args = ap.parse_args(argv)
    if args.ticks < 1:
        ap.error("--ticks must be >= 1")
    if args.before is not None:
        before = Path(args.before).resolve()
        if not (before / "benchmarks" / "tick.py").is_file():
            ap.error(f"--before: {before} has no benchmarks/tick.py")
        if args.rounds < 1:
            ap.error("--rounds must be >= 1")
        return before_after(before, args)
    machine = machine_info()
    res = measure(args.ticks, args.period_ms, args.firmware, args.warmup, not args.no_rt, args.planner)
    info = res["_run"]
    kind = args.planner or bench_config(args.period_ms).planner.kind
    print(f"jamesd tick compute time by phase (µs), {args.ticks} ticks at {args.period_ms:g} ms, planner {kind}, "
          f"{args.firmware.upper()} boards in {info['driver_mode']} mode, emulator excluded, "
          f"{'without' if args.no_rt else 'with'} the RT setup")
    rows = [(name + (" *" if name in SPLIT_ROWS else ""), res[name.strip()]["median"], res[name.strip()]["p99"],
             res[name.strip()]["p99.9"], res[name.strip()]["max"]) for name in ROWS]
    print(format_table(("phase", "median", "p99", "p99.9", "max"), rows))
    print(f"* from the second run, with timing wrappers around every bus recv/send "
          f"({info['timer_overhead_us']:.2f} µs per wrapped call, included)")
    tot = res["total"]
    own = res["total without bus I/O"]

    def verdict(r: dict[str, float]) -> str:
        return "met" if r["median"] <= GOAL_MEDIAN_US and r["p99.9"] <= GOAL_P999_US else "NOT met"

    print(f"goal (median ≤ {GOAL_MEDIAN_US:g} µs, p99.9 ≤ {GOAL_P999_US:g} µs): whole tick including python-can's "
          f"bus calls {verdict(tot)} ({tot['median']:.0f} / {tot['p99.9']:.0f} µs); the daemon's own compute "
          f"without them {verdict(own)} ({own['median']:.0f} / {own['p99.9']:.0f} µs)")
    print(f"planner steps {info['planner_steps']}, saturated ticks {info['saturated_ticks']}, "
          f"overruns {info['overruns']}")
    split_rows = (split(args.ticks, args.period_ms, args.firmware, args.warmup, not args.no_rt, args.planner)
                  if args.split else [])
    if split_rows:
        print("\nwhere the time goes (a third run, timing wrappers around each call, included; µs per tick):")
        print(format_table(("phase: call", "median", "p99", "p99.9"),
                           [(f"{r['phase']}: {r['call']}", r["median"], r["p99"], r["p99.9"]) for r in split_rows]))
    print(machine_line(machine))
    path = write_json("tick", {"ticks": args.ticks, "period_ms": args.period_ms, "firmware": args.firmware,
                               "planner_kind": kind,
                               "realtime": not args.no_rt,
                               "phases_us": {k: v for k, v in res.items() if k != "_run"}, "run": info,
                               "split_us": split_rows}, args.json, machine)
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
