"""--record DIR writes all four pieces and reads back into the emulator-free analysis tools.

The recording is made the way a user makes one: ``examples/fig7_virtual.py`` starts ``jamesd --virtual --record``
as a subprocess, publishes the Fig. 7 task's targets over Zenoh, stops the daemon with ``{"cmd": "stop"}`` and
runs ``jamesd plot`` on the result.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from jamesd import analysis
from jamesd.cli import build_parser, resolve_config
from jamesd.config import Config
from jamesd.io.recorder import CAN_LOG, CONFIG_FILE, RUN_FILE, STATE_FILE, sha256_file
from jamesd.plot import FIGURES
from tests.e2e_helpers import LOADED_HOST
from tests.recording_helpers import write_synthetic

ROOT = Path(__file__).resolve().parents[1]
JUMPS = 2
POSITION_MOVE = 27  # G1 command code (facts §3)


@pytest.fixture(scope="module")
def fig7_run(tmp_path_factory):
    rec = tmp_path_factory.mktemp("fig7") / "rec"
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "fig7_virtual.py"), "--record", str(rec),
                        "--jumps", str(JUMPS), "--min-hold", "2.5", "--max-hold", "3", "--no-rt",
                        *LOADED_HOST],
                       capture_output=True, text=True, timeout=240, check=False)
    assert r.returncode in (0, 2), r.stdout + r.stderr  # 2: a target was approached but not within 1 cm
    return rec, r


def test_all_four_pieces_are_written(fig7_run):
    rec, _ = fig7_run
    for name in (CAN_LOG, STATE_FILE, CONFIG_FILE, RUN_FILE):
        assert (rec / name).stat().st_size > 0, name
    run = analysis.load_recording(rec).run
    assert run["exit_status"] == 0 and run["stop_reason"] == "stop command" and run["faults"] == []
    assert run["weights_sha256"] == sha256_file(run["weights"])
    assert run["loop"]["ticks"] == run["states"]


def test_config_is_the_one_the_command_line_resolved(fig7_run):
    rec, _ = fig7_run
    r = analysis.load_recording(rec)
    argv = r.run["argv"][1:]
    assert r.config == resolve_config(build_parser().parse_args(argv))
    assert r.config.loop.realtime is False  # --no-rt reached the recording


def test_state_stream_reads_back_as_arrays(fig7_run):
    rec, _ = fig7_run
    r = analysis.load_recording(rec)
    assert len(r) == r.run["states"] and r.skipped_maps == 0
    assert np.all(np.diff(r.tick) >= 1) and np.all(np.diff(r.t) > 0)
    assert abs(np.median(np.diff(r.t)) - r.period_s) < 0.2 * r.period_s
    assert r.active[: len(r) - 1].all()
    qd_max = r.config.safety.qd_max_deg_s
    assert np.max(np.abs(r.qd_cmd_deg_s)) <= qd_max + 1e-6
    lo, hi = np.array(r.config.robot.q_min), np.array(r.config.robot.q_max)
    assert np.all(r.q_deg >= lo - 0.5) and np.all(r.q_deg <= hi + 0.5)
    assert analysis.weights_match(r) is True
    # the daemon's own per-tick phase times came along (the previous tick's, so the first map has zeros)
    assert np.all(np.isfinite(r.phase_us)) and np.median(r.phase_us[1:, 2]) > 0.0


def test_targets_are_the_published_ones_and_the_hand_approaches_them(fig7_run):
    rec, _ = fig7_run
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from vision_publisher import reachable_targets
    finally:
        sys.path.remove(str(ROOT / "examples"))
    sent = reachable_targets(JUMPS, 7)
    segs = analysis.target_segments(analysis.load_recording(rec))
    assert [s.seq for s in segs] == list(range(1, JUMPS + 1))
    for s, p in zip(segs, sent, strict=True):
        assert np.allclose(s.p, p)
        assert s.start_distance_m > 0.05  # a visible jump
        assert s.closest_m < 0.03 and s.closest_m < s.start_distance_m / 3
        assert 2.0 < s.t_end - s.t_start < 3.5


def test_can_log_holds_the_commands_of_every_tick_and_the_broadcasts(fig7_run):
    rec, _ = fig7_run
    r = analysis.load_recording(rec)
    log = analysis.read_can_log(rec)
    tx = ~log.is_rx
    assert log.is_rx.any() and tx.any()
    moves = np.array([not log.is_rx[k] and log.arbitration_id[k] >> 8 == 0 and log.dlc[k] > 0
                      and log.data[k][0] & 0x7F == POSITION_MOVE for k in range(len(log))])
    # one POSITION_MOVE per joint per active tick (G1 position streaming)
    n_active = int(r.active.sum())
    assert abs(int(moves.sum()) - 4 * n_active) <= 8
    win = analysis.command_window(log)
    assert win is not None and abs((win[1] - win[0]) - (r.t[-1] - r.t[0])) < 0.5
    load = analysis.bus_load(log, r.config.can.bitrate, *win)
    assert 0.05 < load["load"] < 0.40 and load["load"] < load["load_worst"]


def test_the_example_plotted_the_recording(fig7_run):
    rec, out = fig7_run
    for name in FIGURES:
        assert (rec / "plots" / name).read_bytes()[:4] == b"\x89PNG"
    assert "jamesd plot" in out.stdout and "within 10 mm after" in out.stdout


# -- reading damaged or incomplete recordings -------------------------------------------------------------------

def test_a_state_stream_cut_short_yields_the_complete_maps(tmp_path):
    d = write_synthetic(tmp_path / "cut", ticks=50)
    data = (d / STATE_FILE).read_bytes()
    (d / STATE_FILE).write_bytes(data[: len(data) - 7])
    r = analysis.load_recording(d)
    assert len(r) == 49


def test_malformed_maps_are_skipped_and_counted(tmp_path):
    d = write_synthetic(tmp_path / "bad", ticks=10)
    with open(d / STATE_FILE, "ab") as f:
        f.write(msgpack.packb({"t": 1.0}) + msgpack.packb([1, 2, 3]))
    r = analysis.load_recording(d)
    assert len(r) == 10 and r.skipped_maps == 2


def test_garbage_state_stream_is_a_clear_error(tmp_path):
    d = write_synthetic(tmp_path / "garbage", ticks=5)
    (d / STATE_FILE).write_bytes(b"\xc1\xc1\xc1")
    with pytest.raises(analysis.RecordingError, match=r"state\.msgpack"):
        analysis.load_recording(d)


def test_missing_pieces_name_the_file(tmp_path):
    d = write_synthetic(tmp_path / "nostate", ticks=5)
    (d / STATE_FILE).unlink()
    with pytest.raises(analysis.RecordingError, match="no state stream"):
        analysis.load_recording(d)
    assert len(analysis.read_can_log(d)) == 0  # the recorder's can.log: empty without a bus
    (d / CAN_LOG).unlink()
    with pytest.raises(analysis.RecordingError, match="no CAN log"):
        analysis.read_can_log(d)
    (d / CONFIG_FILE).write_text("[loop]\nperiod_ms = 99\n")
    with pytest.raises(analysis.RecordingError, match="period_ms"):
        analysis.load_recording(d)


def test_maps_with_only_the_contract_fields_read_with_defaults(tmp_path):
    from jamesd.messages import STATE_REQUIRED

    d = write_synthetic(tmp_path / "minimal", ticks=3)
    with open(d / STATE_FILE, "rb") as f:
        full = list(msgpack.Unpacker(f, raw=False))
    (d / STATE_FILE).write_bytes(b"".join(msgpack.packb({k: m[k] for k in STATE_REQUIRED}) for m in full))
    r = analysis.load_recording(d)
    assert len(r) == 3 and r.skipped_maps == 0
    assert np.isnan(r.err).all() and np.isnan(r.phase_us).all() and not r.saturated.any()
    assert "tick phases" not in analysis.format_summary(analysis.summary(r))


def test_synthetic_recording_config_round_trips(tmp_path):
    r = analysis.load_recording(write_synthetic(tmp_path / "rt", ticks=5))
    assert r.config == Config()
