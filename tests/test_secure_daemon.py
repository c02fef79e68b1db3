"""The real `jamesd --virtual` with the secure profile of examples/secure/make-credentials, on a free loopback port:
vision's target is followed; monitor's and an unauthenticated peer's targets, holds and stops have no effect;
monitor reads the state; the daemon listens only where the profile says (wall clock: a few real-CLI tests)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from jamesd_client import ArmClient
from tests.e2e_helpers import stop_all
from tests.test_secure_profile import make_credentials
from tests.zenoh_helpers import endpoint, free_port

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def listening_ports(pid: int) -> set[int]:
    """The TCP ports the process ``pid`` listens on (its socket inodes matched against /proc/net/tcp{,6})."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # 0A: LISTEN
                ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def client_when_up(config_file: Path, proc: subprocess.Popen, timeout: float = 60.0) -> ArmClient:
    """An ArmClient from a client-mode file, once the listener is up (Zenoh's client does not open before)."""
    end = time.monotonic() + timeout
    while True:
        try:
            return ArmClient(connect=(), config_file=str(config_file))
        except zenoh.ZError:
            assert proc.poll() is None, proc.communicate()[1]
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=60, env=ENV)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["usrpwd", pytest.param("tls-router", marks=pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl not installed"))])
def test_only_vision_moves_the_arm(tmp_path: Path, variant: str) -> None:
    port = free_port()
    d = tmp_path / "secure"
    extra = ["--tls", "--router"] if variant == "tls-router" else []
    r = make_credentials(d, "--port", str(port), *extra)
    assert r.returncode == 0, r.stderr
    router = daemon = None
    try:
        if extra:
            router = subprocess.Popen([sys.executable, "-m", "jamesd.router", "--config", str(d / "router.json5")],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
            assert router.stdout is not None and "listening on" in router.stdout.readline()
        daemon = subprocess.Popen([sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--no-status",
                                   "--max-stall-periods", "1000",
                                   "--zenoh-config", str(d / "daemon.json5"), "--duration", "120"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        with client_when_up(d / "monitor.json5", daemon) as monitor:
            st = None
            end = time.monotonic() + 60
            while (st is None or st["mode"] != "active") and time.monotonic() < end:
                assert daemon.poll() is None, daemon.communicate()[1]
                st = monitor.latest_state(0.2)
            assert st is not None and st["mode"] == "active", "the monitor receives no state"
            # only the profile's listener: the router's, or the daemon's own (and never the default 7447)
            listener = router if router is not None else daemon
            assert listening_ports(listener.pid) == {port}
            assert listening_ports(daemon.pid) == (set() if router is not None else {port})

            # neither the monitor's file nor no file at all gets a target in
            start = list(st["x"])
            away = [start[0] + 0.04, start[1], start[2] + 0.02]
            for args, why in ((["--zenoh-config", str(d / "monitor.json5")], "it may not send targets"),
                              (["--connect", endpoint(port)], "no jamesd subscriber")):
                r = run("jamesd_client.target_cli", *args, "--wait", "2", *map(str, away))
                assert r.returncode == 1 and why in r.stderr, (args, r.stdout, r.stderr)
            with ArmClient((endpoint(port),)) as nobody:  # a peer without credentials: opens, never connects
                for arm in (monitor, nobody):
                    arm.send_target(away)
                    arm.hold()
                time.sleep(1.0)
                st = monitor.latest_state(1.0)
                assert st is not None and st["target"] is None and st["targets"] == 0 and not st["held"]
                assert st["rejected"] == 0  # dropped by Zenoh: never arrived, so not even rejected
                assert st["commands_rejected"] == 0

            r = run("jamesd_client.ctl", "status", "--zenoh-config", str(d / "monitor.json5"))
            assert r.returncode == 0 and "mode:    active" in r.stdout, r.stderr
            r = run("jamesd_client.ctl", "hold", "--zenoh-config", str(d / "monitor.json5"), "--timeout", "2")
            assert r.returncode == 1 and "may not send commands" in r.stderr, r.stderr

            # vision's target is followed
            target = [round(v, 3) for v in away]
            r = run("jamesd_client.target_cli", "--zenoh-config", str(d / "vision.json5"), *map(str, target))
            assert r.returncode == 0, r.stderr
            st = monitor.wait_state(lambda s: s["target"] is not None and s["err"] is not None and s["err"] < 0.01,
                                    20.0)
            assert st is not None and st["target"] == pytest.approx(target), "vision's target was not followed"
            seq = st["target_seq"]

            # denied hold, target and stop have no effect on the arm following vision's target
            with ArmClient((endpoint(port),)) as nobody:
                for arm in (monitor, nobody):
                    arm.hold()
                    arm.send_target(start)
                    arm.stop()
                time.sleep(1.0)
            st = monitor.latest_state(1.0)
            assert daemon.poll() is None, "a denied stop stopped the daemon"
            assert st is not None and st["mode"] == "active" and not st["held"]
            assert st["target_seq"] == seq and st["target"] == pytest.approx(target) and st["err"] < 0.01
            assert st["commands_rejected"] == 0  # denied by Zenoh's access control: they never arrived

            # vision's hold and resume are obeyed, and its stop ends the daemon
            vision = ["--zenoh-config", str(d / "vision.json5")]
            assert run("jamesd_client.ctl", "hold", *vision).returncode == 0
            assert monitor.wait_state(lambda s: s["held"], 5.0) is not None
            assert run("jamesd_client.ctl", "resume", *vision).returncode == 0
            r = run("jamesd_client.ctl", "stop", *vision)
            assert r.returncode == 0, r.stderr
        assert daemon.wait(15) == 0
        err = daemon.communicate()[1]
        assert "stop command" in err
    finally:
        stop_all(daemon, router)


def test_a_config_file_in_the_toml_listens_only_where_it_says(tmp_path: Path) -> None:
    """[zenoh] config_file = the profile's daemon.json5 on another port: nothing listens on 7447 (the default
    loopback listener is not added, as it was), the explicit --zenoh-listen endpoints are."""
    from jamesd import cli
    from jamesd.config import load
    from jamesd.io.zenoh import make_config

    port = free_port()
    d = tmp_path / "secure"
    assert make_credentials(d, "--port", str(port)).returncode == 0
    site = tmp_path / "site.toml"
    site.write_text(f'[zenoh]\nconfig_file = "{d / "daemon.json5"}"\n')
    cfg = load(site)
    assert cfg.zenoh.listen == ()
    assert json.loads(make_config(cfg.zenoh).get_json("listen/endpoints")) == [endpoint(port)]
    extra = endpoint(free_port())
    args = cli.build_parser().parse_args(["--config", str(site), "--zenoh-listen", extra])
    zc = cli.resolve_config(args).zenoh
    assert json.loads(make_config(zc).get_json("listen/endpoints")) == [endpoint(port), extra]
    explicit = tmp_path / "explicit.toml"
    explicit.write_text(f'[zenoh]\nconfig_file = "{d / "daemon.json5"}"\nlisten = ["{extra}"]\n')
    assert load(explicit).zenoh.listen == (extra,)

    daemon = subprocess.Popen([sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--no-status",
                               "--config", str(site), "--duration", "60"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        with client_when_up(d / "monitor.json5", daemon) as monitor:
            st = monitor.wait_state(lambda s: s["mode"] == "active", 60.0)
            assert st is not None
            assert listening_ports(daemon.pid) == {port}
        daemon.terminate()
        assert daemon.wait(15) == 0
        assert f"Zenoh listening on {endpoint(port)}" in daemon.communicate()[1]
    finally:
        stop_all(daemon)
