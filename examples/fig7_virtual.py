"""The paper's Fig. 7 task on the emulated arm: a still target that jumps unpredictably, recorded and plotted.

    python examples/fig7_virtual.py                               # recording in runs/fig7, plots in runs/fig7/plots
    python examples/fig7_virtual.py --figures docs/figures --overwrite   # regenerate the README's pictures

What it does, with the commands a user would type:

1. starts ``jamesd --virtual --record DIR --zenoh-listen tcp/127.0.0.1:<free port>`` (the emulated G1 boards and
   arm, the packaged planner weights);
2. acts as the vision process (``examples/vision_publisher.py``'s targets: reachable hand positions near the start
   posture), publishing each target at 30 Hz for a random 3–6 s, then the next;
3. sends ``{"cmd": "stop"}`` and waits for the daemon's clean exit;
4. runs ``jamesd plot DIR --out FIGURES`` (Fig. 7 hand path and targets, Fig. 8 Cartesian positions/velocities,
   Fig. 9 joint positions/velocities with the ±25 °/s saturation and the limits) and prints the run's summary.

Exit status 0 when every target was reached within 1 cm, 2 when one was not, 1 when the daemon failed.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vision_publisher import reachable_targets

from jamesd import analysis
from jamesd.plot import FIGURES
from jamesd_client import ArmClient


def _free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def publish_task(arm: ArmClient, targets: np.ndarray, holds: np.ndarray, rate_hz: float = 30.0) -> None:
    """Publish each target (m) at ``rate_hz`` for its hold time (s), like a camera that sees a still object."""
    for k, (p, hold) in enumerate(zip(targets, holds, strict=True)):
        t0 = time.monotonic()
        nxt = t0
        while (now := time.monotonic()) - t0 < hold:
            if now >= nxt:
                arm.send_target(p, seq=k + 1)
                nxt += 1.0 / rate_hz
            time.sleep(max(0.0, min(nxt - time.monotonic(), 0.01)))
        print(f"target {k + 1}/{len(targets)}: ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m for {hold:.1f} s",
              flush=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point; see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--record", default="runs/fig7", metavar="DIR", help="recording directory (default runs/fig7)")
    ap.add_argument("--figures", metavar="DIR", help="where the PNGs go (default DIR/plots); a directory that "
                    "already holds them (the README's docs/figures) needs --overwrite")
    ap.add_argument("--overwrite", action="store_true", help="with --figures: replace the PNGs already there")
    ap.add_argument("--jumps", type=int, default=5, help="number of targets (default 5)")
    ap.add_argument("--min-hold", type=float, default=3.0, help="shortest still interval, s (default 3)")
    ap.add_argument("--max-hold", type=float, default=6.0, help="longest still interval, s (default 6)")
    ap.add_argument("--seed", type=int, default=7, help="random seed of the targets and intervals (default 7)")
    ap.add_argument("--period-ms", type=float, help="control period, ms (default: the configuration's)")
    ap.add_argument("--firmware", choices=("g1", "g2"), default="g1", help="emulated boards (default g1)")
    ap.add_argument("--no-rt", action="store_true", help="run the daemon without its real-time setup")
    ap.add_argument("--max-stall-periods", type=float, metavar="N",
                    help="the daemon's loop stall bound (default: the configuration's, 3 periods; docs/operation.md)")
    args = ap.parse_args(argv)
    if args.jumps < 1 or not 0 < args.min_hold <= args.max_hold:
        ap.error("need --jumps >= 1 and 0 < --min-hold <= --max-hold")
    rec_dir = Path(args.record)
    figures = Path(args.figures) if args.figures else rec_dir / "plots"
    existing = [figures / name for name in FIGURES if (figures / name).exists()] if args.figures else []
    if existing and not args.overwrite:
        ap.error(f"--figures {figures} already holds {', '.join(p.name for p in existing)}: add --overwrite to "
                 "replace them (docs/figures holds the README's pictures), or choose another directory")
    targets = reachable_targets(args.jumps, args.seed)
    holds = np.random.default_rng(args.seed + 1).uniform(args.min_hold, args.max_hold, size=args.jumps)

    ep = _free_endpoint()
    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--firmware", args.firmware, "--record", str(rec_dir),
           "--zenoh-listen", ep, "--no-status"]
    if args.period_ms is not None:
        cmd += ["--period-ms", str(args.period_ms)]
    if args.no_rt:
        cmd.append("--no-rt")
    if args.max_stall_periods is not None:
        cmd += ["--max-stall-periods", f"{args.max_stall_periods:g}"]
    print("$", " ".join(["jamesd", *cmd[3:]]), flush=True)
    daemon = subprocess.Popen(cmd)
    try:
        with ArmClient((ep,)) as arm:
            if arm.wait_state(lambda st: st["mode"] == "active", 60.0) is None or not arm.wait_connected(10.0):
                print("jamesd did not become active", file=sys.stderr)
                return 1
            publish_task(arm, targets, holds)
            arm.stop()
            rc = daemon.wait(30.0)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(5.0)
    if rc != 0:
        print(f"jamesd exited with status {rc}", file=sys.stderr)
        return 1

    from jamesd.plot import main as plot_main

    print("$", "jamesd plot", rec_dir, "--out", figures, flush=True)
    if plot_main([str(rec_dir), "--out", str(figures)]) != 0:
        return 1
    segs = analysis.target_segments(analysis.load_recording(rec_dir))
    return 0 if len(segs) == args.jumps and all(s.reach_time_s is not None for s in segs) else 2


if __name__ == "__main__":
    sys.exit(main())
