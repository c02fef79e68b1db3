"""SIGKILL while the arm moves (wall clock, real processes). SIGTERM is tests/test_e2e.py (the process) and
tests/faults/test_stop.py (the stop path on simulated time).

The daemon cannot react, so what the boards do afterwards is the whole safety story (docs/safety.md,
command mode). The emulator therefore runs in its own process, ``jamesd-emulator`` on python-can's
``udp_multicast`` interface, and jamesd connects to it with ``--can-interface udp_multicast``; both run inside a
private network namespace (``unshare -rn``, ``lo`` up with multicast and a 224.0.0.0/4 route), so that no
multicast frame leaves this machine. The scenario (``python -m tests.test_e2e_sigkill``, run inside the
namespace) sends a target far enough away that the joints run at the saturation, SIGKILLs jamesd, and measures
from the emulator's side (its status lines: the arm's link angles on its own clock, every 20 ms) how far each
joint travels after the kill. Goal: ≤ 1°, met by the defaults (look-ahead 20 ms, reference band 0.2°: 0.7° by
construction plus the PID's overshoot; measured q0 0.60–0.74° at 21.9–22.6 °/s). The previous defaults (look-ahead
50 ms, band 1°) allow 2.25° by construction (measured q0 2.1°): that bound is what the second run asserts (both
runs are tested).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.e2e_helpers import JOINTS, QD_MAX

ROOT = Path(__file__).resolve().parents[1]
GROUP = "239.74.163.9"  # multicast group, only ever inside the private namespace
TRAVEL_GOAL_DEG = 1.0
STATUS_INTERVAL_S = 0.02  # the emulator's status lines (its link angles)


# --------------------------------------------------------------------------------------------------------------
# SIGKILL in a private network namespace

def _namespace_available() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    r = subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up multicast on && ip route add "
                        "224.0.0.0/4 dev lo"], capture_output=True, timeout=10)
    return r.returncode == 0


PREVIOUS = "[can]\nlookahead_s = 0.05\n\n[loop]\nreference_band_deg = 1.0\n"
"""The defaults before 2026-12-13: reference band 1° + 25 °/s × 50 ms look-ahead = 2.25°, plus the PID's overshoot."""
LOADED_HOST = "\n[safety]\nfeedback_timeout_periods = 100\n"
"""Both runs: a staleness limit of 0.5 s instead of 15 ms. On a loaded host the emulator's process falls behind
and its broadcasts come late; this test is about what the boards do after a kill, not about the watchdog
(tests/faults/test_link_faults.py, on simulated time)."""
MIN_Q0_SPEED_DEG_S = 15.0
"""q0's speed before the kill with the defaults must not drop (measured 20.9–22.6 °/s for the 25 °/s command)."""


@pytest.fixture(scope="module")
def sigkill(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """Both runs at once, each in its own namespace: the default configuration and :data:`PREVIOUS`."""
    if not _namespace_available():
        pytest.skip("no private network namespace (unshare -rn) on this machine: udp_multicast stays off")
    d = tmp_path_factory.mktemp("sigkill")
    default, previous = d / "default.toml", d / "previous.toml"
    default.write_text(LOADED_HOST)
    previous.write_text(PREVIOUS + LOADED_HOST)
    procs = {name: subprocess.Popen(["unshare", "-rn", sys.executable, "-m", "tests.test_e2e_sigkill", *extra],
                                    cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env={**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)})
             for name, extra in (("default", ["--config", str(default)]), ("previous", ["--config", str(previous)]))}
    out = {}
    for name, p in procs.items():
        so, se = p.communicate(timeout=300)  # a loaded host: two emulators, two daemons
        lines = [ln for ln in so.splitlines() if ln.startswith("{")]
        assert p.returncode == 0 and lines, so[-3000:] + se[-3000:]
        out[name] = json.loads(lines[-1])
    return out


def _check_kill(m: dict[str, Any], bound_deg: float, min_speed_deg_s: float) -> None:
    print("SIGKILL travel after the kill (deg):", m["travel_deg"], "speed before (deg/s):", m["speed_before_deg_s"],
          "commanded (deg/s):", m["qd_cmd_before"])
    assert max(abs(v) for v in m["qd_cmd_before"]) >= 0.95 * QD_MAX, "not commanded at the saturation"
    assert max(m["speed_before_deg_s"]) > min_speed_deg_s, "no joint was moving when jamesd was killed"
    assert m["daemon_rc"] == -signal.SIGKILL
    for name, travel in zip([j.name for j in JOINTS], m["travel_deg"], strict=True):
        assert travel <= bound_deg, f"{name} travelled {travel:.2f} deg after SIGKILL (bound {bound_deg} deg)"
    assert m["settled_deg_s"] < 0.5  # and it stays put (the firmware holds its last target)


def test_sigkill_default_configuration_travels_at_most_1_degree(sigkill: dict[str, dict[str, Any]]) -> None:
    """Issue 8's goal with the defaults: every joint travels ≤ 1° after SIGKILL while q0 runs at the saturation.

    By construction the last POSITION_MOVE lies at most loop.reference_band_deg (0.2°) + 25 °/s ×
    can.lookahead_s (0.5°) beyond the measured angle; the rest is the PID's overshoot. Measured (this 2-core VM,
    12 runs): q0 0.60–0.74°, q0 at 21.9–22.6 °/s before the kill; with the whole suite running (load 7–9),
    0.76–0.95° at 16.8–19.8 °/s (3 runs). A band of 0.25° travelled 0.56–0.99° (13 runs);
    below ≈0.18° the band holds streamed motion back
    (tests/test_emulator.py::test_streamed_position_moves_keep_the_boards_trajectory_moving)."""
    from jamesd.config import Config

    c = Config()
    assert c.loop.reference_band_deg + QD_MAX * c.can.lookahead_s < TRAVEL_GOAL_DEG
    _check_kill(sigkill["default"], TRAVEL_GOAL_DEG, MIN_Q0_SPEED_DEG_S)
    assert sigkill["default"]["speed_before_deg_s"][0] > MIN_Q0_SPEED_DEG_S, "q0 slower than before"


def test_sigkill_previous_defaults_travel_within_band_plus_lookahead(sigkill: dict[str, dict[str, Any]]) -> None:
    """can.lookahead_s = 0.05, loop.reference_band_deg = 1 (the defaults before): the last target lies up to
    1° + 1.25° beyond the measured angle, 2.25° worst case plus 0.15° PID overshoot; measured q0 2.1° at
    ≈19 °/s — the 1° goal is not met, which is why the defaults changed."""
    _check_kill(sigkill["previous"], 1.0 + QD_MAX * 0.05 + 0.15, 10.0)


def _inside_namespace(daemon_args: list[str]) -> dict[str, Any]:
    """The SIGKILL scenario; runs inside the private network namespace. Returns the measurements."""
    from jamesd.control.kinematics import ArmKinematics
    from jamesd_client import ArmClient
    from tests.zenoh_helpers import endpoint, free_port

    subprocess.run(["ip", "link", "set", "lo", "up", "multicast", "on"], check=True)
    subprocess.run(["ip", "route", "add", "224.0.0.0/4", "dev", "lo"], check=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    emu = subprocess.Popen([sys.executable, "-m", "jamesd.emulator.cli", "--interface", "udp_multicast",
                            "--channel", GROUP, "--status-interval", str(STATUS_INTERVAL_S)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=env)
    # (the line's own "wall" field: the emulator's monotonic clock since its start, when it printed the line; when
    # this process read it (monotonic); the emulator's simulated time; its link angles deg). Speeds are measured on
    # the emulator's clock, which a loaded host slows down together with the physics it times; the kill is placed
    # on the print times, not on the (loaded, late) receipt times
    track: list[tuple[float, float, float, list[float]]] = []

    ready = threading.Event()

    def read_emulator() -> None:
        assert emu.stdout is not None
        for line in emu.stdout:
            if line.startswith("t="):  # the first status line: the boards are on the bus
                ready.set()
            if " q=[" in line:
                t_emu = float(line[2:].split("s", 1)[0])
                printed = float(line.split("(wall", 1)[1].split("s)", 1)[0])
                q = [float(v) for v in line.split(" q=[", 1)[1].split("]", 1)[0].split(",")]
                track.append((printed, time.monotonic(), t_emu, q))

    threading.Thread(target=read_emulator, daemon=True).start()

    def wait_emulator(seconds: float, timeout: float = 60.0) -> None:
        """Wait until the emulator's clock has run ``seconds`` further (a loaded host: longer than the wall's)."""
        t0, end = track[-1][2], time.monotonic() + timeout
        while track[-1][2] < t0 + seconds and time.monotonic() < end:
            time.sleep(0.01)

    def emulator_speed(window_s: float = 0.1) -> float:
        """The fastest joint's speed over the last ``window_s`` of the emulator's clock (deg/s)."""
        last = track[-1]
        old = next((p for p in reversed(track) if p[2] <= last[2] - window_s), track[0])
        dt = last[2] - old[2]
        return max(abs(a - b) for a, b in zip(last[3], old[3], strict=True)) / dt if dt > 0 else 0.0

    if not ready.wait(180.0):
        emu.kill()
        raise RuntimeError("jamesd-emulator did not start:\n" + (emu.stderr.read() if emu.stderr else ""))
    ep = endpoint(free_port())
    daemon = subprocess.Popen([sys.executable, "-m", "jamesd.cli", "--can-interface", "udp_multicast",
                               "--can-channel", GROUP, "--no-rt", "--max-stall-periods", "1000", "--no-status",
                               "--zenoh-listen", ep, *daemon_args],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    client = ArmClient((ep,))
    try:
        st = client.wait_state(lambda s: s["mode"] == "active", timeout=180.0)
        if st is None:
            daemon.kill()
            raise RuntimeError("jamesd did not become active on udp_multicast:\n"
                               + (daemon.stderr.read() if daemon.stderr else ""))
        assert client.wait_connected(10.0)
        far = ArmKinematics().fk(np.radians([100.0, 40.0, -80.0, 20.0]))  # far from the start posture
        client.send_target(far, seq=1)
        fast = client.wait_state(lambda s: max(abs(v) for v in s["qd_cmd"]) >= 0.95 * QD_MAX, timeout=30.0)
        assert fast is not None, "the joints never reached the saturation"
        wait_emulator(0.2)  # well into the motion
        # kill while commanded at the saturation for 100 ms and moving at speed (the emulator's own reading): the
        # controller eases q0 off for ≈100 ms on the way (down to ≈2 °/s, tests/test_sim_session.py), and a
        # loaded host may leave the joint behind its commands for a while
        run, before = 0, None
        for st in client.states(15.0):
            run = run + 1 if max(abs(v) for v in st["qd_cmd"]) >= 0.95 * QD_MAX else 0
            before = st
            if run >= 10 and emulator_speed() >= MIN_Q0_SPEED_DEG_S:
                break
        t_kill = time.monotonic()
        daemon.send_signal(signal.SIGKILL)
        daemon_rc = daemon.wait(5)
        wait_emulator(2.0)
    finally:
        if daemon.poll() is None:
            daemon.kill()
        client.close()
        emu.send_signal(signal.SIGTERM)
        emu.wait(10)
    printed = np.array([p[0] for p in track])
    printed += min(p[1] - p[0] for p in track)  # on this process's monotonic clock: the least-delayed line's offset
    t = np.array([p[2] for p in track])
    q = np.array([p[3] for p in track])
    k = int(np.searchsorted(printed, t_kill)) - 1  # the last emulator sample before the kill, and the next one
    w = (t_kill - printed[k]) / max(printed[k + 1] - printed[k], 1e-6)
    q_kill = q[k] + w * (q[k + 1] - q[k])  # the arm at the kill, interpolated between the two
    travel = np.abs(q[k + 1:] - q_kill).max(axis=0)
    # speed just before the kill (100 ms window) and at the end (the last 0.5 s)
    k0 = int(np.searchsorted(t, t[k] - 0.1))
    speed_before = np.abs(q[k] - q[k0]) / max(t[k] - t[k0], 1e-3)
    m = int(np.searchsorted(t, t[-1] - 0.5))
    settled = float((np.abs(q[-1] - q[m]) / max(t[-1] - t[m], 1e-3)).max())
    return {"travel_deg": travel.round(3).tolist(), "speed_before_deg_s": speed_before.round(2).tolist(),
            "settled_deg_s": settled, "daemon_rc": daemon_rc, "samples": len(track),
            "qd_cmd_before": before["qd_cmd"] if before else None}


if __name__ == "__main__":
    print(json.dumps(_inside_namespace(sys.argv[1:])))
