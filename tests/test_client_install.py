"""The light client as a vision host installs it: `pip install ./client` into a venv with nothing else.

Its own tests (client/tests, against a stand-in daemon on loopback) must pass there, with no NumPy, no jamesd and
none of the robot stack installed: the proof that the Zenoh contract needs only eclipse-zenoh and msgpack.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_client_installs_alone_and_passes_its_tests(tmp_path: Path) -> None:
    venv = tmp_path / "vision-host"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", f"{ROOT / 'client'}[test]"], capture_output=True,
                       text=True, timeout=600)
    if r.returncode != 0 and ("No matching distribution" in r.stderr or "Could not find" in r.stderr
                              or "connection" in r.stderr.lower()):
        pytest.skip(f"no package index reachable for eclipse-zenoh/msgpack: {r.stderr[-300:]}")
    assert r.returncode == 0, r.stderr
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True,
                            check=True, timeout=120, cwd=tmp_path).stdout.lower()  # not the checkout's egg-info
    installed = {line.split("==")[0] for line in listed.splitlines()}
    assert {"jamesd-client", "eclipse-zenoh", "msgpack"} <= installed
    assert not installed & {"numpy", "jamesd", "pin", "mujoco", "python-can", "scipy"}, installed
    for script in ("jamesd-target", "jamesd-ctl"):
        h = subprocess.run([str(venv / "bin" / script), "--help"], capture_output=True, text=True, timeout=60)
        assert h.returncode == 0 and "usage:" in h.stdout, h.stderr
    t = subprocess.run([str(py), "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=ROOT / "client",
                       capture_output=True, text=True, timeout=600)
    assert t.returncode == 0, t.stdout[-3000:] + t.stderr[-2000:]
    assert " passed" in t.stdout
