"""Operations: the systemd units verified by systemd against a real venv install, and the multi-host setup of
examples/zenoh (a Python Zenoh router, the daemon, a vision client and a monitor, each with its file) on loopback."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jamesd_client import ArmClient
from tests.e2e_helpers import stop_all
from tests.zenoh_helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
UNITS = ("jamesd.service", "jamesd-can@.service", "jamesd-router.service")
VENV = "/opt/jamesd/venv"


@pytest.fixture(scope="module")
def venv(tmp_path_factory) -> Path:
    """The install docs/operation.md makes on the robot PC, in a temporary directory: a venv with jamesd (and the
    jamesd-client distribution it depends on) in it."""
    d = tmp_path_factory.mktemp("opt") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(d)], check=True,
                   timeout=120)
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(d / "bin" / "python"), "install", "-q",
                        "--no-deps", "-e", str(ROOT / "client"), "-e", str(ROOT)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert (d / "bin" / "jamesd").is_file()
    return d


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_units_verify_against_a_real_venv(venv: Path, tmp_path: Path) -> None:
    """The units as shipped, with the install's paths moved into the temporary directory, pass systemd's own
    checks with nothing to report (every ExecStart is an executable of the venv); and the daemon's ExecStart
    command line parses and loads the shipped site configuration."""
    etc = tmp_path / "etc"
    etc.mkdir()
    shutil.copy(ROOT / "systemd" / "config.toml", etc / "config.toml")
    units = tmp_path / "units"
    units.mkdir()
    for unit in UNITS:
        text = (ROOT / "systemd" / unit).read_text()
        assert VENV in text or unit == "jamesd-can@.service"
        text = (text.replace(VENV, str(venv)).replace("/usr/local/sbin/jamesd-can-up", str(ROOT / "systemd" /
                                                                                          "jamesd-can-up"))
                .replace("/etc/jamesd/", f"{etc}/"))
        (units / unit).write_text(text)
    env = {**os.environ, "SYSTEMD_UNIT_PATH": f"{units}:"}  # trailing ':' keeps the default search path
    r = subprocess.run(["systemd-analyze", "verify", "--man=no", *(str(units / u) for u in UNITS)],
                       capture_output=True, text=True, timeout=120, cwd=units, env=env)
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), r.stdout + r.stderr
    unit = (units / "jamesd.service").read_text()
    exec_start = re.search(r"^ExecStart=(.*)$", unit, re.M)
    assert exec_start is not None
    argv = exec_start.group(1).split()
    assert argv[0] == str(venv / "bin" / "jamesd")
    for line in ("LimitRTPRIO=", "LimitMEMLOCK=infinity", "WatchdogSec=", "Type=notify", "RestartPreventExitStatus=3"):
        assert line in unit
    r = subprocess.run([*argv, "--print-config"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and 'interface = "socketcan"' in r.stdout, r.stderr
    router = re.search(r"^ExecStart=(.*)$", (units / "jamesd-router.service").read_text(), re.M)
    assert router is not None
    r = subprocess.run([*router.group(1).split()[:3], "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "router" in r.stdout, r.stderr


def _example_configs(tmp_path: Path, port: int) -> dict[str, Path]:
    """examples/zenoh/*.json5 with the lab address replaced by a loopback port."""
    out = {}
    for name in ("router", "robot", "vision", "monitor"):
        text = (ROOT / "examples" / "zenoh" / f"{name}.json5").read_text()
        assert "tcp/192.168.1.10:7447" in text
        out[name] = tmp_path / f"{name}.json5"
        out[name].write_text(text.replace("tcp/192.168.1.10:7447", f"tcp/127.0.0.1:{port}"))
    return out


def test_vision_robot_and_monitor_through_a_router_on_loopback(tmp_path: Path) -> None:
    port = free_port()
    cfg = _example_configs(tmp_path, port)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    router = subprocess.Popen([sys.executable, "-m", "jamesd.router", "--config", str(cfg["router"])],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    daemon = None
    try:
        assert router.stdout is not None
        assert f"listening on tcp/127.0.0.1:{port}" in router.stdout.readline()
        daemon = subprocess.Popen([sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--no-status",
                                   "--max-stall-periods", "1000",
                                   "--zenoh-config", str(cfg["robot"]), "--duration", "60"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        with ArmClient(connect=(), config_file=str(cfg["vision"])) as vision:
            st = None
            end = time.monotonic() + 60
            while (st is None or st["mode"] != "active") and time.monotonic() < end:
                assert daemon.poll() is None, daemon.communicate()[1]
                st = vision.latest_state(0.2)
            assert st is not None and st["mode"] == "active"
            assert vision.wait_connected(5.0)
            p = [round(v, 3) for v in st["x"]]
            p[2] += 0.01
            seq = vision.send_target(p)
            got = vision.wait_state(lambda s: s.get("target_seq") == seq, 5.0)
            assert got is not None and got["target"] == pytest.approx(p)
        mon = [sys.executable, "-m", "jamesd_client.ctl", "--zenoh-config", str(cfg["monitor"])]
        r = subprocess.run([*mon, "status"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "mode:    active" in r.stdout and f"(seq {seq})" in r.stdout, r.stderr
        r = subprocess.run([*mon, "stop"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert daemon.wait(15) == 0
        err = daemon.communicate()[1]
        assert "Zenoh listening on no endpoint (connect only)" in err  # a client of the router
    finally:
        stop_all(daemon, router)
    assert router.returncode == 0
