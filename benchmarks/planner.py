"""Planner benchmark: μ_0 forward pass vs exact MPC, optimality gaps, training throughput, reach step responses.

Run from the repository root::

    python benchmarks/planner.py                 # everything, full-size certificate (~1-2 min per weights file)
    python benchmarks/planner.py --quick         # smaller held-out sets and runs
    python benchmarks/planner.py --only reach    # just the step-response tables of weights/README.md

Prints tables and writes every number to a JSON file (``--json``, default ``planner_benchmark.json``).

* μ_0: median time of one forward pass of the first stage network (``mu0 = net.mu0(); mu0(ξ)``, as the planner
  calls it), in blocks of 1000 held-out states, for each weights file found (default ``weights/*.npz`` but the
  joint planner's ``joint_*.npz``).
* exact MPC step: the time to re-solve the FH problem for one state warm-started with the shifted previous plan
  (``jamesd.training.exact.ExactSolver``), median over closed-loop runs from held-out states; also the same step
  with scipy's general-purpose L-BFGS-B (``solve_lbfgsb``) for comparison. Ratio = MPC step / μ_0. "numpy floor":
  the three numpy calls a one-hidden-layer forward pass needs at least (same shapes, nothing else), timed the same
  way.
* gaps: ``jamesd.training.exact.certify`` of each weights file (FH chain vs exact FH optimum, RH closed loop vs
  exact MPC; mean, p95, max relative gap).
* training: samples/s of a short timed run of the ERIM trainer (``jamesd.training.erim.train``).
* reach: exact-MPC step responses to a still target 0.30 m away (closure at 1/2/3 s, time to within 1 cm,
  overshoot, peak hand speed) for the ``paper`` and ``reach`` presets, and a distance sweep for ``reach``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from jamesd.planner.problem import NX, POS, PRESETS, Preset, sample_states, step
from jamesd.training import exact

ROOT = Path(__file__).resolve().parents[1]
DIRECTIONS = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1), "-z": (0, 0, -1), "xy": (1, 1, 0), "xz": (1, 0, 1),
              "yz": (0, 1, 1), "xyz": (1, 1, 1)}


def _unit(d: tuple[float, ...]) -> np.ndarray:
    v = np.asarray(d, dtype=float)
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------------------------------------------
# timings

def time_mu0(net: Any, blocks: int = 31, calls: int = 1000) -> dict:
    """Median µs of one μ_0 forward pass ``mu0(ξ)`` (as the planner calls it) on held-out states.

    A block times ``mu0(x)`` over ``calls`` states and the same loop doing nothing; the forward pass is their
    difference per call (``median_us`` over the blocks, ``min_us`` the fastest block).
    """
    mu0 = net.mu0()
    xs = list(sample_states(np.random.default_rng(1), calls, net.preset()))
    for x in xs[:100]:
        mu0(x)
    forward, loop_only = [], []
    for _ in range(blocks):
        t0 = time.perf_counter_ns()
        for x in xs:
            mu0(x)
        t1 = time.perf_counter_ns()
        for _x in xs:
            pass
        t2 = time.perf_counter_ns()
        forward.append((t1 - t0) / calls / 1e3)
        loop_only.append((t2 - t1) / calls / 1e3)
    per_call = np.asarray(forward) - np.asarray(loop_only)
    return {"median_us": float(np.median(per_call)), "min_us": float(np.min(per_call)), "blocks": blocks,
            "calls_per_block": calls}


def time_numpy_floor(net: Any, blocks: int = 31, calls: int = 1000) -> dict:
    """Median µs of the three numpy calls any one-hidden-layer forward pass in numpy needs, with nothing else.

    The same shapes as μ_0 (hidden ``[ν, 7] @ [ξ, 1]``, the logistic on ν values, output ``[3, ν+1] @ [h, 1]``),
    preallocated outputs, the input normalisation and biases folded into the matrices, timed like :func:`time_mu0`
    (with the write of ξ, its loop subtracted): the floor of any numpy μ_0 on this machine, to read μ_0 against.
    """
    from scipy.special import expit

    nu = net.nu
    rng = np.random.default_rng(3)
    hidden = np.asfortranarray(rng.standard_normal((nu, NX + 1))).dot
    output = np.ascontiguousarray(rng.standard_normal((3, nu + 1))).dot
    xi, h, y = np.ones(NX + 1), np.ones(nu + 1), np.zeros(3)
    hv, buf = h[:nu], xi[:NX]
    xs = list(sample_states(np.random.default_rng(1), calls, net.preset()))
    forward, write_only = [], []
    for _ in range(blocks):
        t0 = time.perf_counter_ns()
        for x in xs:
            buf[:] = x
            hidden(xi, hv)
            expit(hv, hv)
            output(h, y)
        t1 = time.perf_counter_ns()
        for x in xs:
            buf[:] = x
        t2 = time.perf_counter_ns()
        forward.append((t1 - t0) / calls / 1e3)
        write_only.append((t2 - t1) / calls / 1e3)
    per_call = np.asarray(forward) - np.asarray(write_only)
    return {"median_us": float(np.median(per_call)), "min_us": float(np.min(per_call))}


def time_mpc_step(p: Preset, n_states: int, steps: int) -> dict:
    """Exact MPC for one state at a time (the daemon's case): ms per warm-started re-solve."""
    solver = exact.ExactSolver(p)
    xs = sample_states(np.random.default_rng(2), n_states, p)
    times, iters = [], []
    with exact.single_thread_blas():
        for x in xs:
            xi, plan = x.copy(), None
            for _ in range(steps):
                warm = None if plan is None else np.concatenate([plan[1:], plan[-1:]])[None]
                t0 = time.perf_counter()
                sol = solver.solve(xi[None], warm)
                times.append(time.perf_counter() - t0)
                iters.append(int(sol.iterations[0]))
                plan = sol.u[0]
                xi = step(xi, plan[0], p.dt)
    t = np.array(times) * 1e3
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "solves": len(t),
            "iterations_median": float(np.median(iters)), "iterations_max": int(np.max(iters))}


def time_lbfgsb_step(p: Preset, n_states: int, steps: int) -> dict:
    """The same MPC step with scipy L-BFGS-B (general-purpose solver, paper's backward recursion gradient)."""
    xs = sample_states(np.random.default_rng(2), n_states, p)
    times = []
    with exact.single_thread_blas():
        for x in xs:
            xi, plan = x.copy(), None
            for _ in range(steps):
                warm = None if plan is None else np.concatenate([plan[1:], plan[-1:]])
                t0 = time.perf_counter()
                plan, _, _ = exact.solve_lbfgsb(xi, p, warm)
                times.append(time.perf_counter() - t0)
                xi = step(xi, plan[0], p.dt)
    t = np.array(times) * 1e3
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "solves": len(t)}


def time_training(p: Preset, samples: int) -> dict:
    """Samples/s of a short ERIM training run (part A's trainer, its default configuration)."""
    from jamesd.training import erim

    cfg = erim.TrainConfig(samples=samples, seed=0)
    res = erim.train(p, cfg)
    return {"samples": int(res.samples), "seconds": float(res.seconds),
            "samples_per_s": float(res.samples / res.seconds), "workers": cfg.workers, "batch": cfg.batch}


# ----------------------------------------------------------------------------------------------------------------
# reach step responses

def step_responses(p: Preset, dist: float, T: float, names: list[str], net: Any = None) -> dict:
    """Step response to a still target ``dist`` m away along each named direction: exact MPC, or the trained μ_0
    of ``net`` when given."""
    xi0 = np.zeros((len(names), NX))
    for b, k in enumerate(names):
        xi0[b, POS] = dist * _unit(DIRECTIONS[k])
    if net is None:
        cl = exact.mpc_closed_loop(xi0, round(T / p.dt), p)
    else:
        cl = exact.policy_closed_loop(lambda x: net.mu(0, x), xi0, round(T / p.dt), p)
    out = {}
    for b, k in enumerate(names):
        m = exact.reach_metrics(cl.xi[b], cl.u[b], p.dt)
        out[k] = {"closure": {f"{t:g}s": c for t, c in m.closure.items()}, "time_within_1cm_s": m.time_within_s,
                  "overshoot_mm": 1e3 * m.overshoot_m, "peak_speed_m_s": m.peak_speed_m_s,
                  "peak_accel_m_s2": m.peak_accel_m_s2, "final_error_mm": 1e3 * m.final_error_m}
    return out


def print_responses(title: str, res: dict) -> None:
    print(f"\n{title}")
    print(f"  {'dir':>5} {'1 s':>7} {'2 s':>7} {'3 s':>7} {'≤1 cm at':>9} {'overshoot':>10} {'peak speed':>11}")
    for k, r in res.items():
        c = r["closure"]
        print(f"  {k:>5} {100 * c.get('1s', np.nan):6.1f}% {100 * c.get('2s', np.nan):6.1f}% "
              f"{100 * c.get('3s', np.nan):6.1f}% {r['time_within_1cm_s']:8.2f}s {r['overshoot_mm']:7.1f} mm "
              f"{r['peak_speed_m_s']:7.3f} m/s")


def reach_section(quick: bool, nets: dict[str, Any]) -> dict:
    out: dict[str, Any] = {}
    for name in ("paper", "reach"):
        names = {"paper": ["x", "z"], "reach": ["x", "xyz"]}[name] if quick else list(DIRECTIONS)
        res = step_responses(PRESETS[name], 0.30, 3.0, names)
        print_responses(f"exact MPC, preset {name}: still target 0.30 m away (closure of the distance, "
                        "time to stay within 1 cm, overshoot, peak hand speed)", res)
        out[name] = res
    sweep = {}
    for d in ((0.6,) if quick else (0.05, 0.1, 0.2, 0.3, 0.45, 0.6)):
        sweep[f"{d:g}"] = step_responses(PRESETS["reach"], d, 4.0, ["x", "xyz"])
    print("\nexact MPC, preset reach: distance sweep (x | xyz)")
    print(f"  {'dist':>6} {'≤1 cm at':>17} {'overshoot mm':>14} {'peak speed m/s':>16}")
    for d, r in sweep.items():
        x, xyz = r["x"], r["xyz"]
        print(f"  {d:>5}m {x['time_within_1cm_s']:7.2f} | {xyz['time_within_1cm_s']:5.2f}s "
              f"{x['overshoot_mm']:6.1f} | {xyz['overshoot_mm']:5.1f} {x['peak_speed_m_s']:7.3f} | "
              f"{xyz['peak_speed_m_s']:5.3f}")
    out["reach_sweep"] = sweep
    for wname, net in nets.items():
        res = step_responses(net.preset(), 0.30, 3.0, ["x", "xyz"] if quick else list(DIRECTIONS), net)
        print_responses(f"trained μ_0 of {wname} in its own closed loop: still target 0.30 m away", res)
        out.setdefault("trained", {})[wname] = res
    return out


def arm_speed_section(n_poses: int) -> dict:
    """Largest hand speed the arm can follow along each direction with every joint within ±qd_max (config), at
    random poses inside Table I (10° margin): an LP per pose and direction, max s s.t. J q̇ = s·d, |q̇_i| ≤ q̇_max,
    with J the central-difference Jacobian of the closed-form FK (m/rad)."""
    from scipy.optimize import linprog

    from jamesd import config
    from jamesd.model.closed_form import hand_position_board

    cfg = config.Config()
    joints = cfg.robot.joints
    lo, hi = np.array(cfg.robot.q_min) + 10.0, np.array(cfg.robot.q_max) - 10.0
    w = np.radians(cfg.safety.qd_max_deg_s)

    def fk(q_deg: np.ndarray) -> np.ndarray:
        return hand_position_board(np.array([j.board_deg(float(q)) for j, q in zip(joints, q_deg, strict=True)]))

    rng = np.random.default_rng(3)
    names = [k for k in DIRECTIONS if not k.startswith("-")]
    speeds = {k: [] for k in names}
    h = 1e-6
    for _ in range(n_poses):
        q = rng.uniform(lo, hi)
        J = np.column_stack([(fk(q + np.degrees(h) * e) - fk(q - np.degrees(h) * e)) / (2 * h) for e in np.eye(4)])
        for k in names:
            for sgn in (1.0, -1.0):
                d = sgn * _unit(DIRECTIONS[k])
                r = linprog(np.r_[np.zeros(4), -1.0], A_eq=np.hstack([J, -d[:, None]]), b_eq=np.zeros(3),
                            bounds=[(-w, w)] * 4 + [(0, None)])
                speeds[k].append(r.x[4] if r.success else 0.0)
    out = {k: {"p10": float(np.percentile(v, 10)), "median": float(np.median(v)), "p90": float(np.percentile(v, 90))}
           for k, v in speeds.items()}
    allv = np.concatenate([np.asarray(v) for v in speeds.values()])
    out["all"] = {"p10": float(np.percentile(allv, 10)), "median": float(np.median(allv)),
                  "p90": float(np.percentile(allv, 90))}
    print(f"\narm: largest followable hand speed with |q̇| ≤ {cfg.safety.qd_max_deg_s:g} °/s ({n_poses} poses in "
          "Table I, both senses; m/s)")
    print(f"  {'dir':>5} {'p10':>7} {'median':>7} {'p90':>7}")
    for k, r in out.items():
        print(f"  {k:>5} {r['p10']:7.3f} {r['median']:7.3f} {r['p90']:7.3f}")
    return out


# ----------------------------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", nargs="*", type=Path, help="weights files (default: weights/*.npz)")
    ap.add_argument("--quick", action="store_true", help="smaller held-out sets and runs")
    ap.add_argument("--only", choices=("timing", "gaps", "training", "reach", "arm"), action="append",
                    help="run only these sections (repeatable)")
    ap.add_argument("--train-samples", type=int, default=40_000, help="samples of the timed training run")
    ap.add_argument("--json", type=Path, default=Path("planner_benchmark.json"), help="JSON output file")
    args = ap.parse_args(argv)
    sections = set(args.only or ("timing", "gaps", "training", "reach", "arm"))
    # the Cartesian planners (joint_*.npz are the joint-space planner's, another format: benchmarks/reach.py)
    weights = args.weights if args.weights is not None else sorted(
        w for w in (ROOT / "weights").glob("*.npz") if not w.name.startswith("joint_"))
    report: dict[str, Any] = {"host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                       "numpy": np.__version__, "machine": platform.machine()},
                              "quick": bool(args.quick), "weights": {}}
    nets = {}
    if weights and sections & {"timing", "gaps", "reach"}:
        from jamesd.planner import network

        for w in weights:
            nets[w.name] = network.load(w)
    elif sections & {"timing", "gaps"}:
        print("no weights files found: μ_0 timing and gaps are skipped (train with jamesd-train)")

    if "timing" in sections:
        print("\ntiming (one state; this machine, single-threaded BLAS for the solver)")
        print(f"  {'weights / preset':<22} {'μ_0 median':>11} {'exact MPC step':>20} {'ratio':>8} "
              f"{'L-BFGS-B MPC step':>18} {'ratio':>9} {'numpy floor':>12}")
        n_states, steps = (2, 60) if args.quick else (5, 150)
        lb_states, lb_steps = (1, 5) if args.quick else (2, 15)
        mpc_cache: dict[str, dict] = {}
        for wname, net in nets.items():
            p = net.preset()
            key = json.dumps([p.alpha, p.beta, p.V, p.VN, p.U, p.N, p.dt, p.pos_range, p.vel_range])
            if key not in mpc_cache:
                mpc_cache[key] = {"exact": time_mpc_step(p, n_states, steps),
                                  "lbfgsb": time_lbfgsb_step(p, lb_states, lb_steps)}
            mu = time_mu0(net)
            mu["numpy_floor"] = time_numpy_floor(net)
            mpc, lb = mpc_cache[key]["exact"], mpc_cache[key]["lbfgsb"]
            ratio = mpc["median_ms"] * 1e3 / mu["median_us"]
            ratio_lb = lb["median_ms"] * 1e3 / mu["median_us"]
            print(f"  {wname:<22} {mu['median_us']:8.2f} µs {mpc['median_ms']:8.3f} ms "
                  f"({mpc['iterations_median']:.0f} it) {ratio:7.0f}× {lb['median_ms']:15.1f} ms {ratio_lb:8.0f}× "
                  f"{mu['numpy_floor']['median_us']:9.2f} µs")
            report["weights"].setdefault(wname, {})["timing"] = {"mu0": mu, "exact_mpc_step": mpc,
                                                                 "lbfgsb_mpc_step": lb, "ratio_exact": ratio,
                                                                 "ratio_lbfgsb": ratio_lb}
        if not nets:
            for name in ("paper", "reach"):
                mpc = time_mpc_step(PRESETS[name], n_states, steps)
                print(f"  {name:<22} {'—':>11} {mpc['median_ms']:8.3f} ms ({mpc['iterations_median']:.0f} it)")
                report.setdefault("exact_mpc_step", {})[name] = mpc

    if "gaps" in sections and nets:
        sizes = {"n_fh": 100, "n_rh": 20, "rh_steps": 150} if args.quick else {}
        print("\noptimality on held-out states (relative cost gap to the exact solution: mean / p95 / max)")
        print(f"  {'weights':<22} {'FH chain vs exact FH':>32} {'RH closed loop vs exact MPC':>34} {'time':>7}")
        for wname, net in nets.items():
            t0 = time.perf_counter()
            cert = exact.certify(net.mu, net.preset(), **sizes)
            dt = time.perf_counter() - t0
            fh, rh = cert["fh"], cert["rh"]
            print(f"  {wname:<22} {100 * fh['mean_rel_gap']:8.3f}% {100 * fh['p95_rel_gap']:8.3f}% "
                  f"{100 * fh['max_rel_gap']:8.3f}% (n={fh['n']}) {100 * rh['mean_rel_gap']:8.3f}% "
                  f"{100 * rh['p95_rel_gap']:8.3f}% {100 * rh['max_rel_gap']:8.3f}% (n={rh['n']}) {dt:6.1f}s")
            report["weights"].setdefault(wname, {})["certificate"] = cert

    if "training" in sections:
        print("\ntraining throughput (jamesd.training.erim.train, default configuration)")
        for name in ("reach",):
            tr = time_training(PRESETS[name], args.train_samples // (4 if args.quick else 1))
            print(f"  {name:<8} {tr['samples_per_s']:10.0f} samples/s ({tr['samples']} samples in "
                  f"{tr['seconds']:.1f} s, {tr['workers']} workers, batch {tr['batch']}); 1e7 samples ≈ "
                  f"{1e7 / tr['samples_per_s']:.0f} s")
            report.setdefault("training", {})[name] = tr

    if "reach" in sections:
        report["reach"] = reach_section(args.quick, nets)

    if "arm" in sections:
        report["arm_hand_speed_m_s"] = arm_speed_section(10 if args.quick else 300)

    args.json.write_text(json.dumps(report, indent=1, default=float))
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
