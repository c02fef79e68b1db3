"""The configuration: James defaults are valid, TOML overrides work, bad keys are named."""

from __future__ import annotations

from pathlib import Path

import pytest

from jamesd import config
from jamesd.config import ConfigError


def test_defaults_validate() -> None:
    cfg = config.load(None)
    assert [j.board for j in cfg.robot.joints] == [11, 11, 12, 12]
    assert [j.channel for j in cfg.robot.joints] == [0, 1, 0, 1]
    assert [j.encoder for j in cfg.robot.joints] == [1261.52, 2523.04, 676.91, 3358.72]
    assert cfg.robot.q_min == (-10.0, -140.0, -115.0, 0.0)
    assert cfg.robot.q_max == (150.0, 100.0, 30.0, 100.0)


def test_table1_maps_inside_firmware_limits() -> None:
    for j in config.Config().robot.joints:
        lo, hi = sorted((j.board_deg(j.q_min), j.board_deg(j.q_max)))
        assert j.fw_min <= lo and hi <= j.fw_max, j.name


def test_ticks_round_trip() -> None:
    for j in config.Config().robot.joints:
        for q in (j.q_min, 0.5 * (j.q_min + j.q_max), j.q_max):
            assert j.q_from_ticks(j.ticks(q)) == pytest.approx(q, abs=1e-9)


def test_toml_override(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[loop]\nperiod_ms = 5\n[clik]\nk_bar = 0.2\n[[robot.joints]]\n[[robot.joints]]\n"
                 "[[robot.joints]]\n[[robot.joints]]\npid = { ki = 7 }\n")
    cfg = config.load(f)
    assert cfg.loop.period_ms == 5.0
    assert cfg.clik.k_bar == 0.2
    assert cfg.robot.joints[3].pid.ki == 7
    assert cfg.robot.joints[3].pid.kp == 32
    assert cfg.robot.joints[0].board == 11


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[loop]\nperod_ms = 5\n", "loop.perod_ms"),
        ("[loop]\nperiod_ms = 50\n", "loop.period_ms"),
        ("[loop]\nperiod_ms = 'fast'\n", "loop.period_ms"),
        ("[safety]\nqd_max_deg_s = 40\n", "safety.qd_max_deg_s"),
        ("[nonsense]\nx = 1\n", "nonsense"),
        ("[[robot.joints]]\n[[robot.joints]]\n[[robot.joints]]\n[[robot.joints]]\nq_max = 200\n",
         "robot.joints[3]"),
    ],
)
def test_bad_keys_are_named(tmp_path: Path, text: str, key: str) -> None:
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        config.load(f)
