"""Recording never endangers the arm: the CAN log and the state stream are written off the control and stop path.

A full disk (a 200 KiB tmpfs in a private mount namespace, or /dev/full), a slow one, a log that raises: the loop
keeps controlling the arm (or, with ``--record-required``, stops it cleanly), one error names the path and the free
space, the state says ``recording`` false, run.json says ``ended_early``, and what was written stays readable.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import can
import pytest

from jamesd import analysis
from jamesd.can.bus import CanBus
from jamesd.can.canlog import CanLog
from jamesd.config import Config
from jamesd.io.recorder import CAN_LOG, RUN_FILE, STATE_FILE, Recorder, read_states
from jamesd.messages import STATE_FIELDS, StateEncoder, decode_state
from jamesd.sim import Simulation

ROOT = Path(__file__).resolve().parents[1]
TARGET = (0.20, -0.20, -0.10)


def _msg(ident: int, data: bytes, **kw: object) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False, **kw)


def _wait(cond, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# -- the CAN log -------------------------------------------------------------------------------------------------

def test_the_can_log_is_candump_that_python_can_reads_back(tmp_path: Path) -> None:
    log = CanLog(tmp_path / "x.log", "can0")
    frame = _msg(0x00B, bytes([0x1B, 1, 2]))
    log.frame(frame, False, 10.0)
    frame.data[0] = 0x99  # the driver rewrites its command frames in place right after sending: the log has a copy
    log.frame(_msg(0x1B1, bytes(8), timestamp=10.5), True)
    log.frame(can.Message(arbitration_id=0x1ABCDEF, data=b"\x01", is_extended_id=True, timestamp=11.0), True)
    log.frame(_msg(0x123, b"", is_remote_frame=True, timestamp=9.0), True)  # earlier stamp: kept non-decreasing
    log.close()
    lines = (tmp_path / "x.log").read_text().splitlines()
    assert lines[:2] == ["(10.000000) can0 00B#1B0102 T", "(10.500000) can0 1B1#0000000000000000 R"]
    back = list(can.CanutilsLogReader(str(tmp_path / "x.log")))
    assert [(m.arbitration_id, m.is_rx, m.is_extended_id, m.is_remote_frame) for m in back] == [
        (0x00B, False, False, False), (0x1B1, True, False, False), (0x1ABCDEF, True, True, False),
        (0x123, True, False, True)]
    assert [m.timestamp for m in back] == [10.0, 10.5, 11.0, 11.0]
    assert log.written == 4 and log.dropped == 0 and log.error is None


def test_a_full_device_stops_the_can_log_once_and_never_raises_into_the_caller() -> None:
    errors: list[str] = []
    log = CanLog("/dev/full", "can0", on_error=errors.append)  # every write: ENOSPC
    frame = _msg(0x1B1, bytes(8), timestamp=1.0)
    end = time.monotonic() + 10.0
    n = 0
    while log.error is None and time.monotonic() < end:  # the first flush (within a second) fails
        log.frame(frame, True)
        n += 1
        time.sleep(0.0005)
    assert log.error is not None and "/dev/full" in log.error and "No space left" in log.error
    for _ in range(100):
        log.frame(frame, True)  # after the failure: counted, returns at once
    log.close()
    assert errors == [log.error]
    assert log.dropped >= 100 and log.written + log.dropped >= n + 100


def test_a_slow_disk_never_blocks_the_bus_frames_are_dropped_and_counted(tmp_path: Path) -> None:
    log = CanLog(tmp_path / "slow.log", "can0", capacity=100)
    gate = threading.Event()
    real_write = log._file.write
    log._file.write = lambda text: (gate.wait(10.0), real_write(text))[1]  # type: ignore[method-assign]
    raw = can.Bus(interface="virtual", channel="rec-slow")
    bus = CanBus(raw, log=log)
    t0 = time.perf_counter()
    for k in range(1000):
        assert bus.send(_msg(0x00B, bytes([k & 0xFF])))
    elapsed = time.perf_counter() - t0
    gate.set()
    log.close()
    bus.close()
    assert elapsed < 2.0  # 1000 sends while the disk does not answer (a blocked write would take 10 s)
    assert bus.sent == 1000 and log.dropped > 0 and log.written + log.dropped == 1000


def test_a_log_that_raises_never_stops_a_frame() -> None:
    class Broken:
        def frame(self, msg: can.Message, rx: bool, timestamp: float | None = None) -> None:
            raise RuntimeError("broken log")

    raw = can.Bus(interface="virtual", channel="rec-broken")
    peer = can.Bus(interface="virtual", channel="rec-broken")
    bus = CanBus(raw, log=Broken())
    assert bus.send(_msg(0x00B, b"\x01"))
    assert peer.recv(1.0) is not None
    peer.send(_msg(0x1B1, b"\x02"))
    assert bus.recv(1.0) is not None
    assert bus.log_errors == 2 and bus.sent == 1 and bus.received == 1
    bus.close()
    peer.shutdown()


# -- the recorder ------------------------------------------------------------------------------------------------

def test_the_recording_is_flushed_at_least_every_second(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r", Config(), {"argv": ["test"]})
    enc = StateEncoder(4)
    for k in range(10):
        enc.msg["tick"] = k
        rec.write_state(enc.pack())
    rec.can_log.frame(_msg(0x1B1, bytes(8), timestamp=1.0), True)
    try:  # readable from the files while the recorder is still open
        assert _wait(lambda: len(list(read_states(tmp_path / "r"))) == 10, 2.5)
        assert _wait(lambda: (tmp_path / "r" / CAN_LOG).stat().st_size > 0, 2.5)
    finally:
        rec.close(exit_status=0)
    run = json.loads((tmp_path / "r" / RUN_FILE).read_text())
    assert "ended_early" not in run and run["states"] == 10 and run["can_frames"] == 1


def test_the_state_fields_of_the_recording_are_in_the_schema() -> None:
    for k in ("recording", "recording_dropped"):
        assert k in STATE_FIELDS and k in StateEncoder(4).msg
    st = decode_state(StateEncoder(4).pack())
    assert st["recording"] is None and st["recording_dropped"] is None


def test_without_record_the_state_says_nil(tmp_path: Path) -> None:
    with Simulation() as sim:
        sim.run(0.05)
        assert sim.state["recording"] is None and sim.state["recording_dropped"] is None


def test_a_healthy_recording_on_simulated_time(tmp_path: Path) -> None:
    with Simulation(record_dir=tmp_path / "rec") as sim:
        sim.run(0.5)
        st = sim.state
        assert st["recording"] is True and st["recording_dropped"] == 0
    run = json.loads((tmp_path / "rec" / RUN_FILE).read_text())
    assert "ended_early" not in run and run["can_frames"] > 0 and run["dropped_can_frames"] == 0


# -- a small full disk (tmpfs in a private mount namespace) ----------------------------------------------------

def _can_mount_tmpfs() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=200k tmpfs /mnt"],
                           capture_output=True, timeout=20)
    return probe.returncode == 0


needs_tmpfs = pytest.mark.skipif(not _can_mount_tmpfs(), reason="no private mount namespaces here (unshare -m)")


def _in_small_tmpfs(mount: Path, keep: Path, command: str, size: str = "200k",
                    timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    """Run ``command`` in a private mount namespace with a ``size`` tmpfs on ``mount``; what it left there is copied
    to ``keep`` (the tmpfs goes with the namespace)."""
    mount.mkdir(parents=True, exist_ok=True)
    keep.mkdir(parents=True, exist_ok=True)
    script = (f"mount -t tmpfs -o size={size} tmpfs {mount} || exit 90; {command}; rc=$?; "
              f"cp -a {mount}/. {keep}/; df -k {mount} >&2; exit $rc")
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=timeout)


_SIM_SCRIPT = textwrap.dedent("""
    import json, sys
    from jamesd.sim import Simulation
    rec, required = sys.argv[1], sys.argv[2] == "required"
    out = {}
    with Simulation(record_dir=rec, record_required=required) as sim:
        sim.target((0.20, -0.20, -0.10), seq=1)
        stopped = sim.run_until(lambda s: s["recording"] is False, timeout_s=60.0)
        out["stopped_at"] = None if stopped is None else stopped["t"]
        if not required:
            sim.target((0.12, -0.21, -0.18), seq=2)
            st = sim.run_until(lambda s: s["target_seq"] == 2 and s["err"] < 0.01, timeout_s=10.0)
            out["reached"] = st is not None
        else:
            sim.run(1.0)
        out["finished"] = sim.finished
        out["last"] = sim.state
    out["exit_status"] = sim.daemon.exit_status
    out["stop_reason"] = sim.daemon.stop_reason
    print(json.dumps(out))
""")


@needs_tmpfs
def test_a_full_disk_on_simulated_time_the_arm_keeps_being_controlled(tmp_path: Path) -> None:
    r = _in_small_tmpfs(tmp_path / "mnt", tmp_path / "kept",
                        f"{sys.executable} -c '{_SIM_SCRIPT}' {tmp_path / 'mnt' / 'rec'} optional")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.splitlines()[-1])
    assert out["stopped_at"] is not None and out["reached"] is True  # the new target reached after the disk filled
    last = out["last"]
    assert last["mode"] == "active" and last["faults"] == [] and last["recording"] is False
    assert last["recording_dropped"] > 0
    assert r.stderr.count("recording stopped:") == 1 and "KiB free" in r.stderr and "internal error" not in r.stderr
    _check_the_kept_recording(tmp_path / "kept" / "rec", tmp_path)


@needs_tmpfs
def test_a_full_disk_with_the_recording_required_stops_the_arm_cleanly(tmp_path: Path) -> None:
    r = _in_small_tmpfs(tmp_path / "mnt", tmp_path / "kept",
                        f"{sys.executable} -c '{_SIM_SCRIPT}' {tmp_path / 'mnt' / 'rec'} required")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.splitlines()[-1])
    assert out["finished"] is True and out["exit_status"] == 4
    assert out["stop_reason"] == "the required recording stopped"
    assert out["last"]["faults"] == [] and "FAULT" not in r.stderr
    assert "--record-required" in r.stderr
    run = json.loads((tmp_path / "kept" / "rec" / RUN_FILE).read_text())
    assert run["exit_status"] == 4 and "ended_early" in run


def _check_the_kept_recording(rec: Path, tmp_path: Path) -> None:
    run = json.loads((rec / RUN_FILE).read_text())
    assert "No space left on device" in run["ended_early"] and "KiB free" in run["ended_early"]
    assert str(rec.name) in run["ended_early"]
    assert run["exit_status"] == 0 and run["dropped_ticks"] > 0
    r = analysis.load_recording(rec)  # what was written before the disk filled reads back
    assert len(r) > 10 and len(r) == len(list(read_states(rec)))
    assert len(analysis.read_can_log(rec)) > 100
    plot = subprocess.run([sys.executable, "-m", "jamesd.cli", "plot", str(rec), "--out", str(tmp_path / "plots")],
                          capture_output=True, text=True, timeout=120)
    assert plot.returncode == 0, plot.stderr
    decode = subprocess.run([sys.executable, "-m", "jamesd.cli", "decode", str(rec)], capture_output=True,
                            text=True, timeout=120)
    assert decode.returncode == 0 and decode.stdout.count("\n") > 100, decode.stderr


@needs_tmpfs
def test_jamesd_virtual_record_on_a_full_disk_keeps_controlling_the_arm(tmp_path: Path) -> None:
    """The user's path: `jamesd --virtual --record DIR` on a 200 KiB filesystem, with a target stream."""
    from jamesd_client import ArmClient
    from tests.zenoh_helpers import endpoint, free_port

    ep = endpoint(free_port())
    mnt, kept = tmp_path / "mnt", tmp_path / "kept"
    cmd = (f"{sys.executable} -m jamesd.cli --virtual --no-rt --max-stall-periods 1000 --duration 8 --zenoh-listen "
           f"{ep} --record {mnt}/rec")
    result: dict[str, subprocess.CompletedProcess[str]] = {}
    runner = threading.Thread(target=lambda: result.setdefault("r", _in_small_tmpfs(mnt, kept, cmd)))
    runner.start()
    seen: list[dict] = []
    with ArmClient((ep,)) as arm:
        assert arm.wait_connected(60.0), "the daemon did not come up"
        arm.send_target(TARGET)
        for st in arm.states(12.0):
            seen.append(st)
            if len(seen) % 50 == 0:
                arm.send_target(TARGET)
            if st["mode"] == "finalized":
                break
    runner.join(60.0)
    r = result["r"]
    assert r.returncode == 0, r.stderr
    assert "internal error" not in r.stderr and "FAULT" not in r.stderr and "failed" not in r.stderr
    assert r.stderr.count("recording stopped:") == 1
    line = next(ln for ln in r.stderr.splitlines() if "recording stopped:" in ln)
    assert f"{mnt}/rec/" in line and "KiB free" in line
    stopped = [s for s in seen if s.get("recording") is False]
    assert stopped, "the state never said the recording stopped"
    after = [s for s in stopped if s["mode"] == "active"]
    assert after and after[-1]["err"] < 0.01 and after[-1]["faults"] == []  # the arm reached the target anyway
    _check_the_kept_recording(kept / "rec", tmp_path)
    assert (kept / "rec" / STATE_FILE).stat().st_size > 0
