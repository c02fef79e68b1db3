"""The real CLI on the wall clock: `jamesd --virtual` as a subprocess, a Zenoh client on loopback. Only what needs a
process: the bare run a fresh install starts, SIGTERM, the stop command over Zenoh, the systemd notify protocol,
the Zenoh config-file (router) deployment, the fig-7 example publisher. The daemon's behaviour (reaching, hold,
faults, limits) is tested on simulated time (tests/test_sim_*.py, tests/faults/).

A loaded host (this machine is shared) slows the imports and the bring-up and may make the loop skip periods:
the waits are long, and the assertions count ticks and frames rather than time where they can."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from jamesd.io.recorder import read_states
from tests.e2e_helpers import (
    JOINTS,
    LOADED_HOST,
    POSITION_MOVE,
    VELOCITY_MOVE,
    TargetStreamer,
    assert_commands_safe,
    assert_stopped_in_order,
    assert_wire_safe,
    commands_to,
    moving_target,
    read_can_log,
    start_daemon,
    velocity_move,
    weights_args,
)
from tests.zenoh_helpers import endpoint, free_port


def _run(*args: str, timeout: float = 120.0, env: dict[str, str] | None = None,
         rt: bool = False) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", *([] if rt else ["--no-rt"]), *LOADED_HOST,
           "--zenoh-listen", endpoint(free_port()), *weights_args(), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})


def test_bare_virtual_run_prints_a_status_line_each_second_and_exits_0() -> None:
    """What a fresh install runs (`jamesd --virtual`, real-time setup on: applied, or warned about when not
    permitted), bounded with --duration and on a free port. The status line comes every 100 ticks: 3 in 3.5 s
    (2 when a loaded host made the loop skip periods)."""
    r = _run("--duration", "3.5", rt=True)
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if "late" in ln]
    assert 2 <= len(lines) <= 3, r.stdout
    for ln in lines:
        for word in ("active", "target", "hand", "err", "late", "overruns", "rejected"):
            assert word in ln
        assert float(ln.split()[0].rstrip("s")) > 0.0  # the loop's time (s)
    assert "finalized" in r.stderr


@pytest.fixture(scope="module")
def sigterm(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """`jamesd --virtual --record DIR` following the moving target at 50 Hz over Zenoh, SIGTERM after 3 s."""
    rec = tmp_path_factory.mktemp("sigterm") / "rec"
    d = start_daemon("--duration", "120", record=rec)
    streamer = TargetStreamer(d.client, moving_target)
    try:
        assert d.client.wait_connected(10.0)
        streamer.start()
        live = list(d.client.states(3.0))
        streamer.stop()
        rc, secs = d.terminate()
    finally:
        if streamer.is_alive():
            streamer.stop()
        d.close()
    return {"rc": rc, "exit_s": secs, "sigterm_wall": d.sigterm_wall, "live": live, "record": rec,
            "stderr": d.stderr}


def test_sigterm_mid_motion_exits_0_within_2s(sigterm: dict[str, Any]) -> None:
    assert sigterm["live"] and max(abs(v) for v in sigterm["live"][-1]["qd_cmd"]) > 2.0, "not moving at SIGTERM"
    assert sigterm["rc"] == 0, sigterm["stderr"][-2000:]
    assert sigterm["exit_s"] < 2.0
    assert "SIGTERM" in sigterm["stderr"] and "finalized" in sigterm["stderr"]


def test_sigterm_stops_the_arm_within_a_period_then_idles_and_disables_the_boards(sigterm: dict[str, Any]) -> None:
    """After SIGTERM the loop finishes the tick under way at most (one POSITION_MOVE per joint; the handler only
    asks the loop to stop at its next deadline), then zero velocity, CONTROLLER_IDLE before DISABLE_PWM_PAD on
    every joint. Counted in frames, not timed: a loaded host may deliver the signal late, never differently."""
    frames = read_can_log(sigterm["record"] / "can.log")
    assert_stopped_in_order(frames)
    t_sig = sigterm["sigterm_wall"]  # the CAN log stamps the sent frames with the wall clock
    for j in JOINTS:
        cmds = [(c, d, t) for c, axis, d, t in commands_to(frames, j.board) if axis == j.channel]
        late = [t for c, _d, t in cmds if c == POSITION_MOVE and t > t_sig]
        assert len(late) <= 1, f"{j.name}: {len(late)} POSITION_MOVE after SIGTERM"
        halt = next(t for c, d, t in cmds if c == VELOCITY_MOVE and velocity_move(d)[0] == 0)
        assert halt > t_sig
    states = list(read_states(sigterm["record"]))
    assert_commands_safe(states)
    assert_wire_safe(frames)


def test_stop_command_over_zenoh_finalizes_with_status_0() -> None:
    d = start_daemon("--duration", "120")
    try:
        assert d.client.wait_connected(10.0)
        d.client.stop()
        t = time.monotonic()
        rc = d.wait_exit(30.0)
        assert time.monotonic() - t < 10.0
    finally:
        d.close()
    assert rc == 0
    assert "stop command" in d.stderr


def test_systemd_notify_ready_watchdog_status_stopping(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(120.0)  # the first message (READY) comes after the imports and the bring-up
    r_env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}  # WATCHDOG=1 every 0.2 s (20 ticks)
    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", *LOADED_HOST, "--zenoh-listen",
           endpoint(free_port()), *weights_args(), "--duration", "3"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, **r_env})
    msgs: list[str] = []
    try:
        while True:
            try:
                msgs.append(srv.recv(4096).decode())
            except TimeoutError:
                break
            if msgs[-1].startswith("STOPPING=1"):
                break
        assert proc.wait(30.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.close()
    ready = [i for i, m in enumerate(msgs) if m.startswith("READY=1")]
    assert len(ready) == 1
    wd = [i for i, m in enumerate(msgs) if m == "WATCHDOG=1"]
    assert len(wd) >= 8 and min(wd) > ready[0]  # only once active, every 20 ticks for 300 ticks
    assert any(m.startswith("STATUS=") and "active" in m for m in msgs)
    assert msgs[-1].startswith("STOPPING=1")


def test_the_fig7_example_vision_publisher_drives_the_daemon() -> None:
    """examples/vision_publisher.py (the paper's Fig. 7 task) against the daemon: every jump reached within 1 cm."""
    root = Path(__file__).resolve().parents[1]
    d = start_daemon("--duration", "120")
    try:
        r = subprocess.run([sys.executable, str(root / "examples" / "vision_publisher.py"), "--connect", d.endpoint,
                            "--jumps", "2", "--min-hold", "6", "--max-hold", "6.5"],
                           capture_output=True, text=True, timeout=120)
    finally:
        d.close()
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("within 1 cm after") == 2 and "never" not in r.stdout


def test_zenoh_config_file_and_connect_like_a_router_deployment(tmp_path: Path) -> None:
    """The daemon dials out (as to a zenohd router) from a Zenoh JSON5 file; this process listens."""
    from jamesd_client import ArmClient

    ep = endpoint(free_port())
    zcfg = tmp_path / "zenoh.json5"
    zcfg.write_text('{ mode: "peer", listen: { endpoints: [] }, connect: { endpoints: ["' + ep + '"] },\n'
                    '  scouting: { multicast: { enabled: false } } }\n')
    with ArmClient((), listen=(ep,)) as arm:
        cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", *LOADED_HOST, "--zenoh-config", str(zcfg),
               *weights_args(), "--duration", "30"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            st = arm.wait_state(lambda s: s["mode"] == "active", timeout=120.0)
            assert st is not None
            assert arm.wait_connected(10.0)
            arm.send_target((0.2, -0.2, -0.2), seq=9)
            st = arm.wait_state(lambda s: s["target_seq"] == 9, timeout=10.0)
            assert st is not None and st["target"] == [0.2, -0.2, -0.2]
            arm.stop()
            assert proc.wait(30.0) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
