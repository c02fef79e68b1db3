"""Soak: `jamesd --virtual` for many minutes with a moving target — lost periods, lateness, memory, CAN frames.

    python benchmarks/soak.py                  # 10 minutes (the reference run)
    python benchmarks/soak.py --minutes 1      # a quick look
    python benchmarks/soak.py --no-rt          # without the real-time setup (SCHED_FIFO / mlockall / gc.freeze)

The daemon runs as the user runs it (`python -m jamesd.cli --virtual --record DIR`, Zenoh on a free loopback port,
multicast scouting off) and stops itself with ``--duration``. This process publishes a target moving on a
Lissajous path around a reachable point (±4 cm, periods 7 s and 11 s) at 30 Hz through :class:`jamesd_client.ArmClient`,
samples the daemon's resident memory (VmRSS from /proc) every ``--rss-interval`` seconds until three seconds before
its ``--duration`` ends (not the shutdown: +8 MiB while stopping), and afterwards reads the
recording: every tick's state (lateness, skipped periods, overruns, tracking error, faults) and the CAN log
(frames sent and received; the received ones decoded again with jamesd's codec to count the rejected ones).

Memory growth is the least-squares slope of RSS over the run after the first minute (warm-up: imports, first
allocations, Zenoh buffers), in KiB per minute, and the difference between the medians of the first and last
post-warm-up minute. Prints a table and writes JSON (default ``benchmarks/results/soak.json``).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import format_table, machine_info, machine_line, stats_us, write_json

from jamesd.can.protocol import Codec
from jamesd.config import Config
from jamesd.control.kinematics import ArmKinematics
from jamesd.io.recorder import read_states
from jamesd_client import ArmClient

WARMUP_S = 60.0
"""RSS samples before this (s after the daemon became active) are warm-up, not growth."""


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_kib(pid: int) -> int | None:
    """Resident set size of ``pid`` (KiB), None once the process is gone."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def target_path(centre: np.ndarray, t: float) -> np.ndarray:
    """The moving target at ``t`` s (m): a Lissajous figure of ±4 cm around ``centre`` in x-z, periods 7 s / 11 s."""
    return centre + 0.04 * np.array([math.sin(2 * math.pi * t / 7.0), 0.0, math.sin(2 * math.pi * t / 11.0)])


def can_counts(log: Path, generation: str, boards: tuple[int, ...], pc: int) -> dict[str, Any]:
    """Frames sent and received in a candump log, and the received ones jamesd's codec rejects (per reason)."""
    codec = Codec(generation, pc, boards=boards)
    sent = received = 0
    for msg in can.CanutilsLogReader(str(log)):
        if msg.is_rx:
            received += 1
            codec.decode(msg)
        else:
            sent += 1
    rejected = sum(codec.rejected)
    return {"sent": sent, "received": received, "rejected": rejected, "rejected_by_reason": codec.rejections()}


class Publisher(threading.Thread):
    """Publishes the moving target at ``rate_hz`` until stopped."""

    def __init__(self, client: ArmClient, centre: np.ndarray, rate_hz: float) -> None:
        super().__init__(daemon=True, name="soak-target")
        self.client, self.centre, self.period = client, centre, 1.0 / rate_hz
        self.stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        t0 = nxt = time.monotonic()
        while not self.stop.is_set():
            self.sent += 1
            self.client.send_target(target_path(self.centre, time.monotonic() - t0), seq=self.sent)
            nxt += self.period
            self.stop.wait(max(0.0, nxt - time.monotonic()))


def soak(minutes: float, rt: bool, rss_interval: float, rate_hz: float, firmware: str,
         keep: Path | None) -> dict[str, Any]:
    """Run the soak; returns the results (see the module docstring)."""
    cfg = Config()
    kin = ArmKinematics(cfg.robot)
    centre = np.array(kin.fk(np.radians([45.0, -10.0, -20.0, 60.0])))
    tmp = tempfile.TemporaryDirectory(prefix="jamesd-soak-") if keep is None else None
    rec = (Path(tmp.name) if tmp else keep) / "rec"
    ep = f"tcp/127.0.0.1:{free_port()}"
    duration = minutes * 60.0
    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--firmware", firmware, "--zenoh-listen", ep,
           "--duration", f"{duration:g}", "--record", str(rec), "--no-status", *([] if rt else ["--no-rt"])]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    client = ArmClient((ep,))
    rss: list[tuple[float, int]] = []
    pub = Publisher(client, centre, rate_hz)
    try:
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            st = client.latest_state(0.2)
            if st is not None and st["mode"] == "active":
                break
            if proc.poll() is not None:
                raise RuntimeError(f"jamesd exited with {proc.returncode} before becoming active:\n"
                                   f"{proc.stderr.read() if proc.stderr else ''}")
        else:
            raise RuntimeError("jamesd did not become active within 60 s")
        t_active = time.monotonic()
        client.wait_connected(5.0)
        pub.start()
        last_print = t_active
        while proc.poll() is None:
            r = rss_kib(proc.pid)
            if r is not None:
                rss.append((time.monotonic() - t_active, r))
            while client.poll_state() is not None:  # keep the subscriber's buffer drained
                pass
            if time.monotonic() - last_print >= 60.0:
                last_print = time.monotonic()
                print(f"  {rss[-1][0] / 60:5.1f} min: RSS {rss[-1][1] / 1024:.1f} MiB", flush=True)
            time.sleep(rss_interval)
        stderr = proc.stderr.read() if proc.stderr else ""
        rc = proc.wait()
    finally:
        pub.stop.set()
        if pub.is_alive():
            pub.join(2.0)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
        client.close()

    states = list(read_states(rec))
    late = np.array([s["late_us"] for s in states])
    err = np.array([s["err"] for s in states if s["err"] is not None])
    last = states[-1]
    qd_cmd = np.abs(np.array([s["qd_cmd"] for s in states])).max()
    rss = [x for x in rss if x[0] < duration - 3.0]  # not the shutdown (stop, close, recorder flush)
    t = np.array([x[0] for x in rss])
    r = np.array([x[1] for x in rss], dtype=float)
    post = t >= min(WARMUP_S, 0.5 * t[-1] if len(t) else 0.0)
    slope = float(np.polyfit(t[post] / 60.0, r[post], 1)[0]) if post.sum() >= 3 else float("nan")
    first = r[post][t[post] <= t[post][0] + 60.0] if post.any() else r
    lastm = r[post][t[post] >= t[post][-1] - 60.0] if post.any() else r
    frames = can_counts(rec / "can.log", firmware, cfg.robot.boards, cfg.robot.pc_address)
    res = {
        "minutes": minutes, "rt": rt, "firmware": firmware, "period_ms": cfg.loop.period_ms, "exit_status": rc,
        "ticks": len(states), "expected_ticks": math.ceil(duration / (cfg.loop.period_ms * 1e-3)),
        "last_tick": last["tick"], "skipped_periods": last["skipped"], "overruns": last["overruns"],
        "late_us": stats_us(late), "faults": last["faults"], "targets_sent": pub.sent,
        "targets_accepted": last["targets"], "targets_rejected": last["rejected"],
        "err_m": {"median": float(np.median(err)), "p95": float(np.percentile(err, 95)), "max": float(err.max())}
        if err.size else None,
        "max_qd_cmd_deg_s": float(qd_cmd),
        "rss_kib": {"start": int(r[0]), "after_warmup": int(np.median(first)), "end": int(np.median(lastm)),
                    "max": int(r.max()), "slope_kib_per_min": slope, "samples": len(r)},
        "rss_series": [[round(a, 1), int(b)] for a, b in rss],
        "can": frames,
        "stderr_tail": stderr.splitlines()[-5:],
    }
    if tmp:
        tmp.cleanup()
    return res


def main(argv: list[str] | None = None) -> int:
    """Command line; returns the exit status (0 when the run finished without a fault)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="soak length (default 10)")
    ap.add_argument("--no-rt", action="store_true", help="run the daemon with --no-rt")
    ap.add_argument("--firmware", choices=("g1", "g2"), default="g1", help="emulated boards (default g1)")
    ap.add_argument("--rate", type=float, default=30.0, help="target publication rate, Hz (default 30)")
    ap.add_argument("--rss-interval", type=float, default=2.0, help="seconds between RSS samples (default 2)")
    ap.add_argument("--keep", metavar="DIR", help="keep the recording in DIR (default: a temporary directory)")
    ap.add_argument("--json", metavar="FILE", help="result file (default benchmarks/results/soak.json)")
    args = ap.parse_args(argv)
    if not args.minutes > 0:
        ap.error("--minutes must be > 0")
    machine = machine_info()
    print(f"soak: jamesd --virtual for {args.minutes:g} min, moving target at {args.rate:g} Hz", flush=True)
    res = soak(args.minutes, not args.no_rt, args.rss_interval, args.rate, args.firmware,
               Path(args.keep) if args.keep else None)
    lt, rs, fr = res["late_us"], res["rss_kib"], res["can"]
    rows = [
        ("exit status", res["exit_status"]), ("ticks recorded / expected", f"{res['ticks']} / {res['expected_ticks']}"),
        ("lost (skipped) periods", res["skipped_periods"]), ("overruns", res["overruns"]),
        ("lateness median / p99 / p99.9 / max (us)",
         f"{lt['median']:.0f} / {lt['p99']:.0f} / {lt['p99.9']:.0f} / {lt['max']:.0f}"),
        ("faults", ", ".join(res["faults"]) or "none"),
        ("targets sent / accepted / rejected",
         f"{res['targets_sent']} / {res['targets_accepted']} / {res['targets_rejected']}"),
        ("tracking error median / p95 / max (mm)", "-" if res["err_m"] is None else
         "{:.1f} / {:.1f} / {:.1f}".format(*(1e3 * res["err_m"][k] for k in ("median", "p95", "max")))),
        ("max commanded joint speed (deg/s)", f"{res['max_qd_cmd_deg_s']:.2f}"),
        ("RSS start / after warm-up / end / max (MiB)", " / ".join(
            f"{rs[k] / 1024:.1f}" for k in ("start", "after_warmup", "end", "max"))),
        ("RSS slope after warm-up (KiB/min)", f"{rs['slope_kib_per_min']:.1f}"),
        ("CAN frames sent / received / rejected", f"{fr['sent']} / {fr['received']} / {fr['rejected']}"),
    ]
    print(format_table(("soak", "value"), rows))
    print(machine_line(machine))
    out = write_json("soak", res, args.json, machine)
    print(f"wrote {out}")
    return 0 if res["exit_status"] == 0 and not res["faults"] else 1


if __name__ == "__main__":
    sys.exit(main())
