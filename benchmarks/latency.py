"""What a vision user feels: target → CAN latency, and the state's age when it reaches a subscriber.

    python benchmarks/latency.py                          # 400 targets at 5 ms and at 10 ms, RT setup on
    python benchmarks/latency.py --targets 50 --periods 10 --no-rt

Each period runs in a fresh Python process (so one run's real-time setup does not touch the next) holding the
real daemon as ``jamesd --virtual`` builds it (:func:`jamesd.compose.build_daemon` with a known python-can
``virtual`` channel, the real clock, real Zenoh listening on a free loopback port, multicast scouting off), and
two helper processes that talk to it over Zenoh as a vision process would:

* a **publisher** (:class:`jamesd_client.ArmClient`) that waits for the daemon to be active, then puts
  ``--targets`` targets, each after a random pause of ``--gap-ms`` (so the puts fall at random phases of the
  loop's period), on a ±4 cm path around a reachable point, logging ``time.monotonic_ns()`` just before each
  put with its ``seq``; then it sends ``stop``;
* a **subscriber** (a Zenoh callback on ``PREFIX/state``) logging ``time.monotonic_ns()`` on each state's arrival
  with the state's ``t``, ``tick`` and ``late_us``.

CLOCK_MONOTONIC is system-wide, so the three processes' times compare directly. In the daemon's process the
CAN bus object of :class:`jamesd.emulator.plant.EmulatedPlant` (``plant.can_bus``, the driver's side of the
virtual bus) is wrapped to log the time of the first frame of every tick's write phase, with the ``seq`` of the
target that tick's controller input carried (the daemon's link, ``link.target.seq``), whether the planner
evaluated μ0 in that tick (``planner.planner_steps`` moved), the tick's wake-up and the time the emulator ran
inside that tick's read phase. Rows (µs, median / p99 / max):

* **target → first command frame** — put → the first CAN frame of the first tick whose input carried the
  target, split into: **Zenoh** (put → the target's arrival in the daemon's process, seen by a second
  subscriber in the daemon's own session: a Python callback, ≈20 µs per target), **in the inbox** (arrival →
  the wake-up of the tick that took it: up to one period; negative when it arrived during that tick's read
  phase, before the link was polled) and **the tick** (wake-up → first frame: the read phase — in
  ``--virtual`` the emulator stepped up to now, then the CAN frames and the link — the controller, the first
  send), **of which the emulator**;
* **target → first command frame without the emulator** — the first row minus the emulator's time inside that
  tick (on the robot the boards run on their own; what remains is what the robot's PC would add);
* **target → first frame μ0 computed from it** — the same up to the first tick in which the
  planner evaluated μ0 on the new target. The planner holds its acceleration for one planner step (the
  weights' ``dt``, 20 ms, trained that way: zero-order hold), so the path's next sample that arrives between
  planner steps changes the command only at the next one; a new target (``--jump-m``: each target that far off
  the previous) is planned on at the tick that takes it (``ReferencePlanner.step(..., new_target=True)``);
* **state age since its time stamp** — arrival at the subscriber minus the state's own time, ``t0 + t`` (``t``
  is the loop time the daemon takes when it fills the state, after the write phase; ``t0`` is the loop clock's
  start, ``RateClock.t0_ns``, known in the daemon's process, so the state message needs no new field): the
  pack, the Zenoh put and the transport to the subscriber's callback;
* **state age since the tick's wake-up** — arrival minus the tick's wake-up (``t0 + tick·period + late_us``),
  when the feedback in that state was read.

Targets superseded before any tick took them (the link keeps only the newest) are counted, not timed.
Expectation (issue 13): target → CAN at most one period + 1 ms (p99). Prints a table; writes JSON (default
``benchmarks/results/latency.json``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import format_table, machine_info, machine_line, stats_us, write_json
from rig import bench_config

SLACK_US = 1000.0
"""The expectation: target → first command frame p99 ≤ one period + this (µs)."""
PATH_AMPLITUDE_M = 0.04
HELPER_RT_PRIORITY = 1
"""``--helpers-fifo``: the publisher's and the subscriber's SCHED_FIFO priority (the daemon's Zenoh threads' too)."""
SETTLE_S = 1.0
"""The publisher's pause after the daemon became active, before the first target (start-up transients)."""


# ---------------------------------------------------------------------------------------------------------------
# the helper processes
def helper_fifo(on: bool) -> bool:
    """``--helpers-fifo``: this helper process on SCHED_FIFO 1 before Zenoh starts its threads (they inherit it)."""
    from jamesd.loop import set_thread_fifo

    return on and set_thread_fifo(threading.get_native_id(), HELPER_RT_PRIORITY)


def run_publisher(connect: str, prefix: str, n: int, gap_ms: tuple[float, float], seed: int,
                  centre: list[float], wait_s: float, jump_m: float = 0.0, fifo: bool = False) -> dict[str, Any]:
    """Wait for an active daemon, put ``n`` targets at random pauses, send ``stop``; the puts' (seq, ns).
    ``jump_m`` > 0: every target is moved ±jump_m/2 along x off the path, alternately (each one a new target)."""
    fifo = helper_fifo(fifo)
    from jamesd_client import ArmClient

    arm = ArmClient((connect,), prefix)
    puts: list[tuple[int, int]] = []
    error = None
    try:
        if not arm.wait_connected(wait_s):
            raise RuntimeError(f"no daemon subscriber matched on {connect} within {wait_s:g} s")
        print("ready", flush=True)
        if arm.wait_state(lambda s: s["mode"] == "active", wait_s) is None:
            raise RuntimeError(f"the daemon on {connect} was not active within {wait_s:g} s")
        time.sleep(SETTLE_S)
        rng = random.Random(seed)
        c = np.asarray(centre, dtype=float)
        t_start = time.monotonic()
        for seq in range(1, n + 1):
            time.sleep(rng.uniform(*gap_ms) * 1e-3)
            s = time.monotonic() - t_start
            p = c + PATH_AMPLITUDE_M * np.array([math.sin(2 * math.pi * s / 7.0), 0.0,
                                                 math.sin(2 * math.pi * s / 11.0)])
            p[0] += 0.5 * jump_m * (1.0 if seq % 2 else -1.0)
            t = time.monotonic_ns()
            arm.send_target(p.tolist(), seq=seq)
            puts.append((seq, t))
        time.sleep(0.3)  # the last target's ticks
    except Exception as exc:  # reported to the parent, which fails the run
        error = f"{type(exc).__name__}: {exc}"
    finally:
        arm.stop()  # the daemon ends the run (also after an error here: it must not wait for its duration)
        time.sleep(0.1)
        arm.close()
    return {"puts": puts, "error": error, "fifo": fifo}


def run_subscriber(connect: str, prefix: str, timeout_s: float, fifo: bool = False) -> dict[str, Any]:
    """Log every state's arrival (ns) with its t, tick and late_us until the daemon's final state (or timeout)."""
    fifo = helper_fifo(fifo)
    import zenoh

    from jamesd.messages import MessageError, decode_state
    from jamesd_client import client_config

    recs: list[tuple[int, float, int, float]] = []
    bad = [0]
    done = threading.Event()

    def on_state(sample: Any) -> None:
        t = time.monotonic_ns()
        try:
            st = decode_state(sample.payload.to_bytes())
        except MessageError:
            bad[0] += 1
            return
        if st["mode"] == "active":  # the loop's states (not the finalized one that shutdown publishes)
            recs.append((t, float(st["t"]), int(st["tick"]), float(st["late_us"])))
        elif st["mode"] == "finalized":
            done.set()

    session = zenoh.open(client_config((connect,)))
    sub = session.declare_subscriber(f"{prefix}/state", on_state)
    print("ready", flush=True)
    done.wait(timeout_s)
    sub.undeclare()
    session.close()
    return {"states": recs, "bad": bad[0], "saw_final": done.is_set(), "fifo": fifo}


# ---------------------------------------------------------------------------------------------------------------
# the daemon's side
class SendProbe:
    """Wraps the daemon's plant: per tick, the first command frame's time, the target seq, μ0 evaluated or not."""

    def __init__(self, daemon: Any) -> None:
        self.daemon = daemon
        plant = daemon.plant
        self.rows: list[tuple[int, int, int, int, int, int]] = []  # tick, seq (-1 none), mu0, wake, send, emu ns
        self._pending = False
        self._steps = 0
        self._emu_ns = 0
        self._row: list[int] = []
        write, send, advance = plant.write, plant.can_bus.send, plant.emulator.advance
        clock = time.monotonic_ns

        def timed_advance(dt: float) -> None:
            t0 = clock()
            advance(dt)
            self._emu_ns += clock() - t0

        def probed_write(cmd: Any, now: float) -> None:
            d = self.daemon
            steps = d.controller.planner.planner_steps
            seq = d.link.target.seq if d.link.target.newest is not None else None
            self._row = [d.clock.tick, -1 if seq is None else int(seq), int(steps != self._steps),
                         d.clock.wake_ns, 0, self._emu_ns]
            self._steps = steps
            self._emu_ns = 0
            self._pending = True
            write(cmd, now)
            self._pending = False

        def probed_send(msg: Any, *args: Any, **kwargs: Any) -> Any:
            r = send(msg, *args, **kwargs)
            if self._pending:
                self._pending = False
                self._row[4] = clock()
                self.rows.append(tuple(self._row))  # type: ignore[arg-type]
            return r

        plant.emulator.advance = timed_advance
        plant.write = probed_write
        plant.can_bus.send = probed_send


class ArrivalProbe:
    """A second subscriber on the target key in the daemon's own Zenoh session: when each target reached the
    daemon's process (ns, by seq). A Python callback on a Zenoh thread of its own (≈20 µs per target, 13–22 a
    second), put on SCHED_FIFO like the daemon's own callback threads once the daemon's loop is (``LINK_RT_PRIORITY``),
    so that the probe's own wake-up does not add to the hop it measures."""

    def __init__(self, daemon: Any, key: str) -> None:
        from jamesd.daemon import LINK_RT_PRIORITY
        from jamesd.loop import set_thread_fifo
        from jamesd.messages import MessageError, decode_target

        self.arrivals: dict[int, int] = {}
        elevated: set[int] = set()

        def on_target(sample: Any) -> None:
            t = time.monotonic_ns()
            if daemon.realtime["sched_fifo"] and not elevated:
                elevated.add(threading.get_native_id())
                set_thread_fifo(threading.get_native_id(), LINK_RT_PRIORITY)
            try:
                seq = decode_target(sample.payload.to_bytes()).seq
            except MessageError:
                return
            if seq is not None:
                self.arrivals.setdefault(int(seq), t)

        # undeclared when the daemon closes its session
        self._sub = daemon.link.session.declare_subscriber(key, on_target)


def _helper(role: str, *args: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--role", role, *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _collect(proc: subprocess.Popen[str], name: str, timeout_s: float) -> dict[str, Any]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise RuntimeError(f"the {name} did not finish within {timeout_s:g} s:\n{err}") from None
    if proc.returncode != 0 or not out.strip():
        raise RuntimeError(f"the {name} exited with {proc.returncode}:\n{err}")
    return json.loads(out.strip().splitlines()[-1])  # type: ignore[no-any-return]


def measure_period(period_ms: float, n_targets: int, gap_ms: tuple[float, float], rt: bool, firmware: str,
                   seed: int, arrival_probe: bool = True, jump_m: float = 0.0, helpers_fifo: bool = False,
                   zenoh_runtime_other: bool = False) -> dict[str, Any]:
    """One run at ``period_ms``: the daemon here, the publisher and the subscriber in their own processes."""
    import logging

    from jamesd.compose import RunOptions, build_daemon
    from jamesd.control.kinematics import ArmKinematics

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    cfg = bench_config(period_ms, realtime=rt)
    connect, prefix = cfg.zenoh.listen[0], cfg.zenoh.prefix
    centre = ArmKinematics(cfg.robot).fk(np.radians([45.0, -10.0, -20.0, 60.0])).tolist()  # the soak's centre
    limit_s = 60.0 + n_targets * gap_ms[1] * 1e-3  # the daemon's own end if the publisher never says stop
    opts = RunOptions(virtual=True, emulator_firmware=firmware, duration_s=limit_s,
                      virtual_channel=f"jamesd-latency-{os.getpid()}")
    daemon = build_daemon(cfg, opts)
    probe = SendProbe(daemon)
    if zenoh_runtime_other:  # the comparison: only the callback threads on SCHED_FIFO, as before 2026-12-22
        daemon.link._threads.elevate_runtime = lambda: None
    arrival = ArrivalProbe(daemon, f"{prefix}/target") if arrival_probe else None
    fifo = ["--helpers-fifo"] if helpers_fifo else []
    sub = _helper("subscriber", "--connect", connect, "--prefix", prefix, "--timeout", f"{limit_s + 30:g}", *fifo)
    pub = _helper("publisher", "--connect", connect, "--prefix", prefix, "--targets", str(n_targets),
                  "--gap-ms", f"{gap_ms[0]:g}", f"{gap_ms[1]:g}", "--seed", str(seed),
                  "--centre", json.dumps(centre), "--jump-m", f"{jump_m:g}", *fifo)
    try:
        for proc, name in ((sub, "subscriber"), (pub, "publisher")):  # their imports and sessions before the loop
            line = proc.stdout.readline() if proc.stdout is not None else ""
            if line.strip() != "ready":
                raise RuntimeError(f"the {name} did not start: {line}{proc.stderr.read() if proc.stderr else ''}")
        status = daemon.run()
    except BaseException:
        for proc in (pub, sub):
            proc.kill()
            proc.wait()
        daemon.shutdown()
        raise
    pubres = _collect(pub, "publisher", 30.0)
    subres = _collect(sub, "subscriber", 30.0)
    if pubres["error"]:
        raise RuntimeError(f"publisher: {pubres['error']}")
    if status != 0:
        raise RuntimeError(f"the daemon exited with status {status}: {daemon.faults}")
    if helpers_fifo and not (pubres["fifo"] and subres["fifo"]):
        raise RuntimeError("--helpers-fifo: SCHED_FIFO not permitted for the publisher or the subscriber")
    res = analyse(period_ms, probe.rows, pubres["puts"], arrival.arrivals if arrival else {}, subres, daemon, rt)
    res["zenoh_threads"] = zenoh_threads()
    return res


def zenoh_threads() -> dict[str, str]:
    """Zenoh's runtime threads in this process and their scheduling (they outlive the daemon's session)."""
    from jamesd.io.zenoh import ZENOH_RUNTIME_THREAD
    from jamesd.loop import process_threads

    names = {os.SCHED_FIFO: "FIFO", os.SCHED_OTHER: "OTHER"}
    out = {}
    for tid, name in sorted(process_threads().items(), key=lambda kv: kv[1]):
        if ZENOH_RUNTIME_THREAD.fullmatch(name):
            with contextlib.suppress(OSError):
                pol = os.sched_getscheduler(tid)
                out[name] = f"{names.get(pol, pol)} {os.sched_getparam(tid).sched_priority}"
    return out


def analyse(period_ms: float, rows: list[tuple[int, int, int, int, int, int]], puts: list[list[int]],
            arrivals: dict[int, int], sub: dict[str, Any], daemon: Any, rt: bool) -> dict[str, Any]:
    """Latencies per target and ages per state (µs) from the probes', the publisher's and the subscriber's logs."""
    r = np.array(rows, dtype=np.int64).reshape(-1, 6)
    seqs, mu0, wake, send, emu = r[:, 1], r[:, 2].astype(bool), r[:, 3], r[:, 4], r[:, 5]
    parts: dict[str, list[float]] = {k: [] for k in (
        "target_to_can_us", "zenoh_us", "inbox_us", "tick_work_us", "emulator_in_tick_us",
        "target_to_can_without_emulator_us", "target_to_can_mu0_us")}
    superseded = superseded_mu0 = unseen = 0
    for seq, t_put in puts:
        idx = np.flatnonzero(seqs >= seq)
        if idx.size == 0:
            unseen += 1
            continue
        i = idx[0]
        if seqs[i] != seq:
            superseded += 1
            continue
        parts["target_to_can_us"].append((send[i] - t_put) * 1e-3)
        if seq in arrivals:
            parts["zenoh_us"].append((arrivals[seq] - t_put) * 1e-3)
            parts["inbox_us"].append((wake[i] - arrivals[seq]) * 1e-3)
        parts["tick_work_us"].append((send[i] - wake[i]) * 1e-3)
        parts["emulator_in_tick_us"].append(emu[i] * 1e-3)
        parts["target_to_can_without_emulator_us"].append((send[i] - emu[i] - t_put) * 1e-3)
        jdx = idx[mu0[idx]]
        if jdx.size == 0 or seqs[jdx[0]] != seq:
            superseded_mu0 += 1
            continue
        parts["target_to_can_mu0_us"].append((send[jdx[0]] - t_put) * 1e-3)
    clock = daemon.clock
    st = np.array(sub["states"], dtype=float).reshape(-1, 4)
    recv_ns, t_s, tick, late_us = st[:, 0], st[:, 1], st[:, 2], st[:, 3]
    age = (recv_ns - clock.t0_ns - t_s * 1e9) * 1e-3
    age_wake = (recv_ns - clock.t0_ns - tick * clock.period_ns - late_us * 1e3) * 1e-3
    stats = daemon.clock.stats
    return {
        "period_ms": period_ms, "realtime": daemon.realtime, "loadavg_after": [round(v, 2) for v in os.getloadavg()],
        "targets_sent": len(puts), "targets_timed": len(parts["target_to_can_us"]),
        "superseded": superseded, "superseded_before_mu0": superseded_mu0, "not_seen": unseen,
        "ticks": int(stats.count), "overruns": int(stats.overruns), "skipped": int(stats.skipped),
        "states_received": len(age), "bad_states": sub["bad"], "planner_step_ms": daemon.controller.planner.dt * 1e3,
        **{k: stats_us(v) for k, v in parts.items()},
        "state_age_us": stats_us(age), "state_age_since_wake_us": stats_us(age_wake),
        "rt_requested": rt, "helpers_fifo": bool(sub.get("fifo")),
        "samples_us": {k: [round(v, 1) for v in vals] for k, vals in parts.items()},  # per timed target, in order
    }


# ---------------------------------------------------------------------------------------------------------------
def run_child(period_ms: float, args: argparse.Namespace) -> dict[str, Any]:
    """Run one period in a fresh Python process; its results."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--periods", f"{period_ms:g}",
           "--targets", str(args.targets), "--gap-ms", f"{args.gap_ms[0]:g}", f"{args.gap_ms[1]:g}",
           "--firmware", args.firmware, "--seed", str(args.seed), *(["--no-rt"] if args.no_rt else []),
           *(["--helpers-fifo"] if args.helpers_fifo else []),
           *(["--zenoh-runtime-other"] if args.zenoh_runtime_other else []),
           *(["--no-arrival-probe"] if args.no_arrival_probe else []), "--jump-m", f"{args.jump_m:g}"]
    limit = 180.0 + args.targets * args.gap_ms[1] * 1e-3 * 2
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=limit, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"latency benchmark child failed ({' '.join(cmd)}):\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


ROWS: tuple[tuple[str, str], ...] = (
    ("target → first command frame", "target_to_can_us"),
    ("  Zenoh: put → in the daemon's process", "zenoh_us"),
    ("  in the inbox until the tick's wake-up", "inbox_us"),
    ("  the tick: wake-up → first frame", "tick_work_us"),
    ("    of which the emulator (--virtual)", "emulator_in_tick_us"),
    ("target → first command frame, no emulator", "target_to_can_without_emulator_us"),
    ("target → first frame μ0 computed from it", "target_to_can_mu0_us"),
    ("state age since its time stamp", "state_age_us"),
    ("state age since the tick's wake-up", "state_age_since_wake_us"),
)


def main(argv: list[str] | None = None) -> int:
    """Entry point: one fresh process per period, the table, the JSON (or a helper role)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=400, help="targets published per period (default 400)")
    ap.add_argument("--periods", type=float, nargs="+", default=[5.0, 10.0], help="loop periods, ms (default 5 10)")
    ap.add_argument("--gap-ms", type=float, nargs=2, default=[45.0, 75.0], metavar=("MIN", "MAX"),
                    help="random pause between two targets, ms (default 45 75: longer than a planner step)")
    ap.add_argument("--firmware", choices=("g1", "g2"), default="g1", help="emulated boards (default g1)")
    ap.add_argument("--no-rt", action="store_true", help="without the daemon's real-time setup")
    ap.add_argument("--no-arrival-probe", action="store_true",
                    help="without the second target subscriber in the daemon's process (no Zenoh/inbox split)")
    ap.add_argument("--helpers-fifo", action="store_true",
                    help="the publisher and the subscriber on SCHED_FIFO 1 (as a vision process on an unloaded or "
                         "real-time host; needs CAP_SYS_NICE)")
    ap.add_argument("--zenoh-runtime-other", action="store_true",
                    help="for comparison: leave the daemon's Zenoh runtime threads on SCHED_OTHER (only its callback "
                         "threads on SCHED_FIFO, as jamesd did before 2026-12-22)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the publisher's pauses (default 1)")
    ap.add_argument("--jump-m", type=float, default=0.0,
                    help="move every target ±JUMP/2 off the path along x, alternately: each a new target, not the "
                         "path's next sample (m; default 0: the path)")
    ap.add_argument("--json", metavar="PATH", help="result file (default benchmarks/results/latency.json)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--role", choices=("publisher", "subscriber"), help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--prefix", default="james/arm", help=argparse.SUPPRESS)
    ap.add_argument("--timeout", type=float, default=600.0, help=argparse.SUPPRESS)
    ap.add_argument("--centre", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    gap = (float(args.gap_ms[0]), float(args.gap_ms[1]))
    if args.role == "publisher":
        print(json.dumps(run_publisher(args.connect, args.prefix, args.targets, gap, args.seed,
                                       json.loads(args.centre), wait_s=60.0, jump_m=args.jump_m,
                                       fifo=args.helpers_fifo)))
        return 0
    if args.role == "subscriber":
        print(json.dumps(run_subscriber(args.connect, args.prefix, args.timeout, fifo=args.helpers_fifo)))
        return 0
    if args.targets < 1:
        ap.error("--targets must be >= 1")
    if not 0.0 < gap[0] <= gap[1]:
        ap.error("--gap-ms needs 0 < MIN <= MAX")
    if args.child:
        print(json.dumps(measure_period(args.periods[0], args.targets, gap, not args.no_rt, args.firmware,
                                        args.seed, not args.no_arrival_probe, args.jump_m, args.helpers_fifo,
                                        args.zenoh_runtime_other)))
        return 0
    machine = machine_info()
    results = [run_child(p, args) for p in args.periods]
    print(f"jamesd --virtual over Zenoh (loopback): target → CAN latency and state age (µs), {args.targets} targets "
          f"per period at random pauses of {gap[0]:g}–{gap[1]:g} ms, {args.firmware.upper()} boards, "
          f"{'without' if args.no_rt else 'with'} the RT setup, publisher and subscriber on "
          f"{'SCHED_FIFO 1' if args.helpers_fifo else 'SCHED_OTHER'}"
          + (f", each target {args.jump_m * 1e3:g} mm off the previous (a new target)" if args.jump_m else ""))
    headers = ["row"] + [f"{r['period_ms']:g} ms {k}" for r in results for k in ("median", "p99", "max")]
    rows = [[label] + [r[key][k] for r in results for k in ("median", "p99", "max")] for label, key in ROWS]
    print(format_table(headers, rows))
    for r in results:
        lim = r["period_ms"] * 1e3 + SLACK_US
        p99 = r["target_to_can_us"]["p99"]
        ok = p99 <= lim
        print(f"{r['period_ms']:g} ms: target → CAN p99 {p99:.0f} µs, expected ≤ one period + 1 ms = {lim:.0f} µs: "
              f"{'met' if ok else 'NOT met'}; μ0 on the new target p99 {r['target_to_can_mu0_us']['p99']:.0f} µs "
              f"(planner step {r['planner_step_ms']:g} ms); targets sent {r['targets_sent']}, timed "
              f"{r['targets_timed']}, superseded {r['superseded']}; states {r['states_received']}; "
              f"overruns {r['overruns']}")
    print(machine_line(machine))
    print("Zenoh's threads in the daemon's process: " + ", ".join(f"{k} {v}" for k, v in
                                                                 results[0]["zenoh_threads"].items()))
    path = write_json("latency", {"targets": args.targets, "gap_ms": list(gap), "firmware": args.firmware,
                                  "jump_m": args.jump_m, "helpers_fifo": args.helpers_fifo,
                                  "zenoh_runtime_other": args.zenoh_runtime_other,
                                  "periods": results}, args.json, machine)
    print(f"results: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
