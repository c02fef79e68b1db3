"""jamesd-target and jamesd-ctl against a stand-in daemon: exit 0 only when the daemon follows, else 1 and why."""

from __future__ import annotations

import subprocess
import sys
import time

import msgpack
import pytest
from conftest import FakeDaemon, free_endpoint

from jamesd_client import ArmClient, ctl, target_cli


def _target(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "jamesd_client.target_cli", *args], capture_output=True, text=True,
                          timeout=60)


def test_jamesd_target_exits_0_when_its_target_is_followed(daemon: FakeDaemon) -> None:
    r = _target("0.2", "-0.2", "-0.1", "--connect", daemon.endpoint)
    assert r.returncode == 0, r.stderr
    assert "followed by jamesd" in r.stdout and daemon.target == pytest.approx([0.2, -0.2, -0.1])


def test_jamesd_target_exits_1_with_the_reason(daemon: FakeDaemon) -> None:
    daemon.held = True
    r = _target("0.2", "-0.2", "-0.1", "--connect", daemon.endpoint, "--wait", "1")
    assert r.returncode == 1 and "held" in r.stderr and "jamesd-ctl resume" in r.stderr
    daemon.held, daemon.mode, daemon.faults = False, "fault", ["board 11: no position feedback"]
    r = _target("0.2", "-0.2", "-0.1", "--connect", daemon.endpoint, "--wait", "1")
    assert r.returncode == 1 and "board 11" in r.stderr


def test_jamesd_target_without_a_daemon_exits_1() -> None:
    r = _target("0.2", "-0.2", "-0.1", "--connect", free_endpoint(), "--wait", "0.3")
    assert r.returncode == 1 and "no jamesd subscriber" in r.stderr


def test_jamesd_target_repeat_exits_0_when_the_last_is_followed(daemon: FakeDaemon) -> None:
    r = _target("0.2", "-0.2", "-0.1", "--connect", daemon.endpoint, "--repeat", "50", "--count", "10")
    assert r.returncode == 0, r.stderr
    assert "sent 10 targets at 50 Hz" in r.stdout and daemon.seq == 10


@pytest.mark.parametrize("args", [["nan", "0", "0"], ["9", "0", "0"], ["0", "0", "0", "--repeat", "-1"]])
def test_jamesd_target_usage_errors_exit_2(args: list[str]) -> None:
    assert _target(*args, "--connect", free_endpoint()).returncode == 2


@pytest.mark.parametrize("parser", [target_cli.build_parser, ctl.build_parser])
def test_help_is_plain_text(parser) -> None:
    text = parser().format_help()
    assert "``" not in text and ":class:" not in text and "usage:" in text


def test_jamesd_ctl_status_shows_the_rejections_per_reason(daemon: FakeDaemon) -> None:
    with ArmClient((daemon.endpoint,)) as arm:
        assert arm.wait_connected(5.0)
        for _ in range(3):
            arm.send_raw_target(b"garbage")
        arm.send_raw_target(msgpack.packb({"p": [float("nan"), 0.0, 0.0]}))
        time.sleep(0.3)
    r = subprocess.run([sys.executable, "-m", "jamesd_client.ctl", "status", "--connect", daemon.endpoint],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "mode:    active" in r.stdout and "(not_msgpack 3, non_finite 1)" in r.stdout
