"""The `jamesd` command line: flags, configuration errors, exit statuses (`jamesd-target`: client/tests and
tests/test_ctl.py)."""

from __future__ import annotations

import subprocess
import tomllib
from pathlib import Path

import pytest

from jamesd import cli
from jamesd.config import Config, from_dict, load
from jamesd.io.recorder import config_to_toml

ROOT = Path(__file__).resolve().parents[1]


def test_print_config_round_trips(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--print-config"]) == 0
    text = capsys.readouterr().out
    assert from_dict(tomllib.loads(text)) == Config()


def test_flags_override_the_config_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nperiod_ms = 20.0\n[zenoh]\nprefix = \"lab/arm\"\n")
    assert cli.main(["--config", str(f), "--period-ms", "5", "--can", "can7", "--zenoh-listen",
                     "tcp/127.0.0.1:9000", "--zenoh-connect", "tcp/10.0.0.1:7447", "--no-rt", "--print-config"]) == 0
    got = from_dict(tomllib.loads(capsys.readouterr().out))
    assert got.loop.period_ms == 5.0 and got.loop.realtime is False
    assert got.can.interface == "socketcan" and got.can.channel == "can7"
    assert got.zenoh.prefix == "lab/arm"
    assert got.zenoh.listen == ("tcp/127.0.0.1:9000",) and got.zenoh.connect == ("tcp/10.0.0.1:7447",)


def test_any_python_can_interface(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--can-interface", "pcan", "--can-channel", "PCAN_USBBUS1", "--print-config"]) == 0
    got = from_dict(tomllib.loads(capsys.readouterr().out))
    assert (got.can.interface, got.can.channel) == ("pcan", "PCAN_USBBUS1")


def test_zenoh_config_file_drops_the_default_listen(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--zenoh-config", str(tmp_path / "z.json5"), "--print-config"]) == 0
    got = from_dict(tomllib.loads(capsys.readouterr().out))
    assert got.zenoh.config_file.endswith("z.json5") and got.zenoh.listen == ()


@pytest.mark.parametrize(("text", "key"), [
    ("[loop]\nperiod_ms = 50.0\n", "loop.period_ms"),
    ("[loop]\nperod_ms = 5.0\n", "loop.perod_ms"),
    ("[safety]\nqd_max_deg_s = 40.0\n", "safety.qd_max_deg_s"),
    ("[zenoh]\nmode = \"router\"\n", "zenoh.mode"),
    ("[bogus]\nx = 1\n", "bogus"),
])
def test_bad_configuration_names_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                         key: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    assert cli.main(["--config", str(f), "--print-config"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "configuration error" in err and key in err


def test_period_flag_out_of_range(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--period-ms", "2", "--print-config"]) == cli.EXIT_USAGE
    assert "loop.period_ms" in capsys.readouterr().err


def test_usage_errors_exit_2() -> None:
    for argv in (["--can", "can0", "--virtual"], ["--virtual", "--can-channel", "x"], ["--duration", "0"],
                 ["--log-level", "loud"]):
        with pytest.raises(SystemExit) as ei:
            cli.main(argv)
        assert ei.value.code == 2


def test_shipped_example_config_loads() -> None:
    cfg = load(ROOT / "systemd" / "config.toml")
    assert cfg.can.interface == "socketcan" and cfg.can.channel == "can0"


def test_resolved_config_toml_is_loadable_by_jamesd(tmp_path: Path) -> None:
    f = tmp_path / "resolved.toml"
    f.write_text(config_to_toml(Config()))
    assert load(f) == Config()


def test_systemd_unit_has_the_required_settings() -> None:
    unit = (ROOT / "systemd" / "jamesd.service").read_text()
    for line in ("Type=notify", "WatchdogSec=", "CPUSchedulingPolicy=fifo", "CPUSchedulingPriority=",
                 "LimitRTPRIO=", "LimitMEMLOCK=infinity", "Restart=on-failure", "RestartPreventExitStatus=3",
                 "/etc/jamesd/config.toml", "jamesd-can@can0.service"):
        assert line in unit
    can_unit = (ROOT / "systemd" / "jamesd-can@.service").read_text()
    assert "jamesd-can-up %i 1000000" in can_unit
    script = (ROOT / "systemd" / "jamesd-can-up").read_text()
    assert "bitrate" in script and 'ip link set "$iface" up' in script
    out = subprocess.run(["sh", "-n", str(ROOT / "systemd" / "jamesd-can-up")], capture_output=True)
    assert out.returncode == 0
