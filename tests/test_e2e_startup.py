"""The real CLI refusing to start (wall clock, `jamesd --virtual` as a subprocess): a corrupt, truncated or
wrong-shaped weights file, a configuration whose joint limits exceed the firmware's, bad options. Each asserts the
exit status, a message naming the problem, and (for the files) that nothing reached the bus. All run at once:
they fail in the first second after the imports. A board that does not answer at start-up is
tests/faults/test_link_faults.py (simulated time)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jamesd.planner.network import DEFAULT_WEIGHTS
from tests.zenoh_helpers import endpoint, free_port


def _weights_corrupt(d: Path) -> Path:
    p = d / "corrupt.npz"
    p.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)  # a zip signature, then garbage
    return p


def _weights_truncated(d: Path) -> Path:
    p = d / "truncated.npz"
    data = DEFAULT_WEIGHTS.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def _weights_wrong_shape(d: Path) -> Path:
    p = d / "wrong_shape.npz"
    with np.load(DEFAULT_WEIGHTS) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["K"] = arrays["K"][..., :-1]  # one state component short
    np.savez(p, **arrays)
    return p


def _config_beyond_firmware(d: Path) -> Path:
    text = subprocess.run([sys.executable, "-m", "jamesd.cli", "--print-config"], capture_output=True, text=True,
                          check=True).stdout
    # q0: board = -q - 30; Table I q_max 150 -> board -180, the firmware's fw_min is -210; q_max 185 -> -215
    assert "q_max = 150.0" in text
    p = d / "beyond.toml"
    p.write_text(text.replace("q_max = 150.0", "q_max = 185.0", 1))
    return p


CASES = {
    "corrupt weights": (_weights_corrupt, "--weights", 1, ("planner weights", "corrupt.npz")),
    "truncated weights": (_weights_truncated, "--weights", 1, ("planner weights", "truncated.npz")),
    "wrong-shaped weights": (_weights_wrong_shape, "--weights", 1, ("planner weights", "wrong_shape.npz", "K")),
    "limits beyond the firmware's": (_config_beyond_firmware, "--config", 2,
                                     ("robot.joints[0]", "outside the firmware limits")),
}


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    d = tmp_path_factory.mktemp("startup")
    procs = {}
    for name, (make, flag, _rc, _words) in CASES.items():
        rec = d / f"rec-{len(procs)}"
        cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--max-stall-periods", "1000",
               "--zenoh-listen", endpoint(free_port()),
               flag, str(make(d)), "--duration", "5", "--record", str(rec)]
        procs[name] = (subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                        env={**os.environ, "PYTHONUNBUFFERED": "1"}), rec)
    out = {}
    for name, (p, rec) in procs.items():
        so, se = p.communicate(timeout=180)  # a loaded host: the imports alone may take tens of seconds
        out[name] = (subprocess.CompletedProcess(p.args, p.returncode, so, se), rec)
    return out


@pytest.mark.parametrize("name", list(CASES))
def test_refused_at_start_up_with_a_message_and_nothing_on_the_bus(
        results: dict[str, tuple[subprocess.CompletedProcess[str], Path]], name: str) -> None:
    r, rec = results[name]
    _make, _flag, rc, words = CASES[name]
    assert r.returncode == rc, r.stderr
    for w in words:
        assert w in r.stderr, (w, r.stderr)
    assert "Traceback" not in r.stderr
    log = rec / "can.log"
    assert not log.exists() or log.stat().st_size == 0  # refused before the bus was opened


@pytest.mark.parametrize("bad", [["--period-ms", "3"], ["--weights", "/nonexistent.npz"]])
def test_bad_start_options_exit_nonzero_with_a_message(bad: list[str]) -> None:
    r = subprocess.run([sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--zenoh-listen",
                        endpoint(free_port()), *bad, "--duration", "2"], capture_output=True, text=True, timeout=180)
    assert r.returncode in (1, 2)
    assert ("loop.period_ms" in r.stderr) or ("nonexistent.npz" in r.stderr)
    assert "Traceback" not in r.stderr
