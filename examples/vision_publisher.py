"""The paper's Fig. 7 task as a stand-in vision process: a still target that jumps after unpredictable intervals.

Run the daemon, then this script::

    jamesd --virtual &
    python examples/vision_publisher.py --jumps 5

Each target is a hand position the arm can reach (the forward kinematics of a random posture near the start
posture, inside the joint limits), held still for a random 3–6 s, then replaced. Like a camera it republishes
the current target at ``--rate`` Hz (only the newest sample matters to jamesd). It prints, per target, the
closest the hand came and how long it took to get within 1 cm, from the daemon's state stream.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from jamesd.config import RobotConfig
from jamesd.control.kinematics import ArmKinematics
from jamesd_client import DEFAULT_CONNECT, ArmClient


def reachable_targets(n: int, seed: int, spread_deg: float = 25.0, margin_deg: float = 10.0) -> np.ndarray:
    """``n`` hand positions [n, 3] (m): postures within ``spread_deg`` of the start posture (in front of the
    robot, where the arm works against gravity comfortably), at least ``margin_deg`` inside every joint limit."""
    robot = RobotConfig()
    kin = ArmKinematics(robot)
    rng = np.random.default_rng(seed)
    m = np.radians(margin_deg)
    q0 = np.radians(robot.start_q_deg)
    s = np.radians(spread_deg)
    lo = np.maximum(kin.q_min + m, q0 - s)
    hi = np.minimum(kin.q_max - m, q0 + s)
    out: list[np.ndarray] = []
    while len(out) < n:
        q = rng.uniform(lo, hi)
        x = np.array(kin.fk(q))
        if not out or np.linalg.norm(x - out[-1]) > 0.08:  # a visible jump
            out.append(x)
    return np.array(out)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 when every target was reached within 1 cm."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jumps", type=int, default=5, help="number of targets (default 5)")
    ap.add_argument("--min-hold", type=float, default=3.0, help="shortest still interval, s (default 3)")
    ap.add_argument("--max-hold", type=float, default=6.0, help="longest still interval, s (default 6)")
    ap.add_argument("--rate", type=float, default=30.0, help="republish rate, Hz (a camera's frame rate)")
    ap.add_argument("--seed", type=int, default=7, help="random seed of the targets and intervals")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help=f"default {DEFAULT_CONNECT[0]}")
    ap.add_argument("--prefix", default="james/arm")
    args = ap.parse_args(argv)
    targets = reachable_targets(args.jumps, args.seed)
    rng = np.random.default_rng(args.seed + 1)
    holds = rng.uniform(args.min_hold, args.max_hold, size=args.jumps)
    reached_all = True
    with ArmClient(tuple(args.connect or DEFAULT_CONNECT), args.prefix) as arm:
        if not arm.wait_connected(10.0):
            print("no jamesd on the target key; is the daemon running?", file=sys.stderr)
            return 1
        for k, (p, hold) in enumerate(zip(targets, holds, strict=True)):
            t0 = time.monotonic()
            best = float("inf")
            t_reach = None
            next_pub = t0
            while time.monotonic() - t0 < hold:
                now = time.monotonic()
                if now >= next_pub:
                    arm.send_target(p, seq=k + 1)
                    next_pub += 1.0 / args.rate
                st = arm.poll_state()
                while st is not None:
                    if st["target_seq"] == k + 1 and st["err"] is not None:
                        best = min(best, st["err"])
                        if t_reach is None and st["err"] < 0.01:
                            t_reach = now - t0
                    st = arm.poll_state()
                time.sleep(0.002)
            reached_all &= t_reach is not None
            print(f"target {k + 1}: ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m held {hold:.1f} s: closest "
                  f"{best * 1e3:.1f} mm, within 1 cm after " + (f"{t_reach:.2f} s" if t_reach else "never"))
    return 0 if reached_all else 2


if __name__ == "__main__":
    sys.exit(main())
