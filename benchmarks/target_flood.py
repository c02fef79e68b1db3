"""Garbage on the target key: valid targets at 30 Hz plus another publisher's garbage, through the real daemon.

    python benchmarks/target_flood.py                       # garbage at 0, 500 and 10000 Hz, 12 s each
    python benchmarks/target_flood.py --rates 0 10000 --seconds 20 --no-rt

Per row, ``jamesd --virtual --record`` runs on a free loopback port; a publisher process (its own process, as
another host's would be: it takes no GIL of the daemon's) sends valid targets at 30 Hz (each with its own ``seq``,
alternating between two reachable points) and garbage at the row's rate (random bytes, NaN, wrong length, unknown
keys, out of range, oversize), reliably (congestion control BLOCK: every payload reaches the daemon). The daemon
validates every sample in Zenoh's callback thread, so the row shows:

* valid sent / followed — targets sent, and how many of them the state stream echoed (``target_seq``); with
  newest-valid-wins semantics a target can only be missed when a newer *valid* one arrived within the same tick
  (≥ 33 ms apart here, so none should be);
* garbage sent / counted — payloads sent, and the daemon's ``rejected`` count (every one must be counted; the
  ``rejected_by`` histogram is in the JSON);
* the loop's phases from the recording's run.json (µs, median / p99.9): lateness, control, publish, and the whole
  tick; ``read`` also holds the emulator (``--virtual`` steps it in the read phase), so the flood's cost on the
  tick shows as the difference between rows (the callback runs on Zenoh's thread and takes the GIL).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import format_table, machine_info, machine_line, write_json

ROOT = Path(__file__).resolve().parents[1]
VALID_HZ = 30.0
POINTS = ((0.20, -0.20, -0.10), (0.17, -0.21, -0.14))

PUBLISHER = r"""
import math, os, random, sys, time
import msgpack, zenoh
from jamesd_client import client_config
from jamesd_client.messages import encode_target
ep, valid_hz, garbage_hz, seconds = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
points = ((0.20, -0.20, -0.10), (0.17, -0.21, -0.14))
rng = random.Random(1)
kinds = [lambda: os.urandom(rng.randint(1, 40)), lambda: msgpack.packb({"p": [math.nan, 0.0, 0.0]}),
         lambda: msgpack.packb({"p": [0.1, 0.2]}), lambda: msgpack.packb({"p": [0.1, 0.2, 0.3], "x": 1}),
         lambda: msgpack.packb({"p": [9.0, 0.0, 0.0]}), lambda: b"\x00" * 2048, lambda: msgpack.packb([1, 2, 3])]
garbage = [k() for k in kinds for _ in range(20)]
s = zenoh.open(client_config((ep,)))
pub = s.declare_publisher("james/arm/target", congestion_control=zenoh.CongestionControl.BLOCK,
                          reliability=zenoh.Reliability.RELIABLE)
while not pub.matching_status.matching:
    time.sleep(0.01)
time.sleep(0.5)
t0 = time.monotonic()
nv = ng = 0
while (t := time.monotonic() - t0) < seconds:
    while nv < t * valid_hz:
        nv += 1
        pub.put(encode_target(points[nv % 2], stamp=time.time(), seq=nv))
    while ng < t * garbage_hz:
        pub.put(garbage[ng % len(garbage)])
        ng += 1
    time.sleep(0.001)
time.sleep(0.5)
s.close()
print(nv, ng)
"""


def run_row(garbage_hz: float, seconds: float, rt: bool) -> dict:
    """One daemon run with the flood at ``garbage_hz``; what was sent, followed, counted, and the loop's phases."""
    sys.path.insert(0, str(ROOT))
    from jamesd_client import ArmClient
    from tests.zenoh_helpers import endpoint, free_port

    ep = endpoint(free_port())
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "rec"
        cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-status", "--max-stall-periods", "1000",
               "--zenoh-listen", ep,
               "--duration", f"{seconds + 8:g}", "--record", str(rec), *([] if rt else ["--no-rt"])]
        daemon = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        seqs: set[int] = set()
        last: dict = {}
        with ArmClient((ep,)) as arm:
            if not arm.wait_connected(60.0):
                daemon.kill()
                raise RuntimeError("the daemon did not come up: " + (daemon.communicate()[1] or "")[-2000:])
            pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, ep, str(VALID_HZ), str(garbage_hz),
                                    str(seconds)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            end = time.monotonic() + seconds + 30.0
            while pub.poll() is None and time.monotonic() < end:
                for st in arm.states(0.2):
                    last = st
                    if st.get("target_seq") is not None:
                        seqs.add(st["target_seq"])
            out, err = pub.communicate(timeout=30.0)
            if pub.returncode != 0:
                raise RuntimeError(f"publisher failed: {err}")
            for st in arm.states(0.5):
                last = st
        arm_stop = subprocess.run([sys.executable, "-m", "jamesd_client.ctl", "stop", "--connect", ep],
                                  capture_output=True, text=True, timeout=60)
        daemon.wait(60.0)
        run = json.loads((rec / "run.json").read_text())
    n_valid, n_garbage = (int(v) for v in out.split())
    p = run["loop"]["percentiles_us"]
    return {"garbage_hz": garbage_hz, "seconds": seconds, "valid_sent": n_valid,
            "valid_followed": len(seqs & set(range(1, n_valid + 1))), "garbage_sent": n_garbage,
            "rejected": last.get("rejected"), "rejected_by": last.get("rejected_by"), "accepted": last.get("targets"),
            "overruns": run["loop"]["overruns"], "ticks": run["loop"]["ticks"], "percentiles_us": p,
            "stopped_by_ctl": arm_stop.returncode == 0, "realtime": run["loop"]["realtime"]}


def main(argv: list[str] | None = None) -> int:
    """Entry point: one row per garbage rate, a table, the JSON result file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[0.0, 500.0, 10000.0], metavar="HZ",
                    help="garbage rates, Hz (default 0 500 10000)")
    ap.add_argument("--seconds", type=float, default=12.0, help="flood duration per row, s (default 12)")
    ap.add_argument("--no-rt", action="store_true", help="run the daemon without its real-time setup")
    ap.add_argument("--json", metavar="PATH", help="result file (default benchmarks/results/target_flood.json)")
    args = ap.parse_args(argv)
    machine = machine_info()
    rows = [run_row(r, args.seconds, not args.no_rt) for r in args.rates]

    def ph(row: dict, name: str) -> str:
        q = row["percentiles_us"][name]
        return f"{q['p50']:.0f} / {q['p99.9']:.0f}"

    table = [[f"{r['garbage_hz']:g}", r["valid_sent"], r["valid_followed"], r["garbage_sent"], r["rejected"],
              ph(r, "late"), ph(r, "control"), ph(r, "publish"), r["overruns"]] for r in rows]
    print(format_table(["garbage Hz", "valid sent", "followed", "garbage sent", "counted", "late µs",
                        "control µs", "publish µs", "overruns"], table))
    print("(µs: median / p99.9 over the run; read, which holds the emulator, is in the JSON)")
    print(machine_line(machine))
    path = write_json("target_flood", {"valid_hz": VALID_HZ, "rows": rows}, args.json, machine)
    print(f"wrote {path}")
    ok = all(r["valid_followed"] == r["valid_sent"] and r["rejected"] == r["garbage_sent"] for r in rows)
    print("every valid target followed and every garbage payload counted" if ok else
          "NOT every valid target followed / garbage payload counted")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
