"""The arm's rating in its robot description: the URDF's <limit velocity> (jamesd.model.rating)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from jamesd.config import ConfigError, RobotConfig, beyond_rating, load
from jamesd.model import URDF_PATH, pinocchio_model
from jamesd.model.build import RATED_SPEED_DEG_S, james_arm_urdf
from jamesd.model.rating import MissingJointError, RatingError, arm_rating

ROOT = Path(__file__).resolve().parents[1]
NAMES = [j.name for j in RobotConfig().joints]


def test_james_is_rated_25_deg_s_on_every_joint_in_the_packaged_urdf() -> None:
    assert RATED_SPEED_DEG_S == 25.0
    r = arm_rating(URDF_PATH, NAMES)
    assert [j.name for j in r.joints] == NAMES
    assert r.velocity_deg_s == pytest.approx((25.0,) * 4, abs=1e-12)
    assert [j.velocity_rad_s for j in r.joints] == pytest.approx([0.4363323129985824] * 4, abs=1e-15)
    assert [j.effort_nm for j in r.joints] == [12.0, 12.0, 6.0, 6.0]
    assert r.source == str(URDF_PATH) and r.slowest().velocity_deg_s == pytest.approx(25.0)
    # the rolling shoulder's mimic halves turn at half of q0's rating
    for half in arm_rating(URDF_PATH, ["q0_half_a", "q0_half_b"]).joints:
        assert half.velocity_deg_s == pytest.approx(12.5)


def test_pinocchio_reads_the_same_rating() -> None:
    model = pinocchio_model()
    for name in NAMES:
        jid = model.getJointId(name)
        assert math.degrees(model.velocityLimit[model.joints[jid].idx_v]) == pytest.approx(RATED_SPEED_DEG_S)


def test_the_generator_writes_the_rating() -> None:
    assert james_arm_urdf() == URDF_PATH.read_text(encoding="utf-8")
    assert james_arm_urdf().count(f'velocity="{math.radians(RATED_SPEED_DEG_S)!r}"') == 4


def test_another_arm_brings_its_own_rating() -> None:
    cfg = load(ROOT / "examples" / "arm7" / "config.toml")
    r = arm_rating(ROOT / "examples" / "arm7" / "arm7.urdf", [j.name for j in cfg.robot.joints])
    assert len(r.joints) == 7
    assert r.slowest().velocity_rad_s == pytest.approx(1.2)


def _urdf(tmp_path: Path, limit: str) -> Path:
    p = tmp_path / "arm.urdf"
    p.write_text(f'<robot name="a"><link name="b"/><link name="c"/><joint name="q0" type="revolute">'
                 f'<parent link="b"/><child link="c"/><axis xyz="0 0 1"/>{limit}</joint></robot>')
    return p


@pytest.mark.parametrize(("limit", "match"), [
    ("", "has no <limit>"),
    ('<limit lower="-1" upper="1" effort="1"/>', "must be a positive number of rad/s, not None"),
    ('<limit lower="-1" upper="1" effort="1" velocity="0"/>', "not '0'"),
    ('<limit lower="-1" upper="1" effort="1" velocity="nan"/>', "not 'nan'"),
    ('<limit lower="-1" upper="1" effort="1" velocity="fast"/>', "is not a number"),
])
def test_a_joint_without_a_usable_rating_is_an_error_naming_file_and_joint(tmp_path: Path, limit: str,
                                                                          match: str) -> None:
    p = _urdf(tmp_path, limit)
    with pytest.raises(RatingError, match=match) as info:
        arm_rating(p, ["q0"])
    assert str(p) in str(info.value) and "'q0'" in str(info.value)


def test_missing_joint_and_unreadable_file(tmp_path: Path) -> None:
    p = _urdf(tmp_path, '<limit lower="-1" upper="1" effort="1" velocity="1"/>')
    with pytest.raises(MissingJointError, match="no joint 'q9'"):
        arm_rating(p, ["q9"])
    with pytest.raises(MissingJointError, match="cannot read the robot description"):
        arm_rating(tmp_path / "missing.urdf", ["q0"])
    (tmp_path / "bad.urdf").write_text("<robot")
    with pytest.raises(RatingError, match="cannot read"):
        arm_rating(tmp_path / "bad.urdf", ["q0"])


# -- the configuration's speeds against the rating (jamesd.config) ---------------------------------------------

def _toml(tmp_path: Path, safety: str) -> Path:
    p = tmp_path / "site.toml"
    p.write_text(f"[safety]\n{safety}\n")
    return p


@pytest.mark.parametrize("safety", ["qd_max_deg_s = 90", "qd_limit_deg_s = 90",
                                    "qd_limit_deg_s = 90\nqd_max_deg_s = 90",  # the case: 3.6x the rating
                                    "qd_limit_deg_s = 30\nqd_max_deg_s = 25.5"])
def test_a_speed_above_the_rating_is_refused_naming_value_rating_and_source(tmp_path: Path, safety: str) -> None:
    with pytest.raises(ConfigError) as info:
        load(_toml(tmp_path, safety))
    msg = str(info.value)
    key, value = safety.splitlines()[-1].split(" = ")
    assert f"safety.{key} = {value} deg/s is above the arm's rating, 25 deg/s" in msg
    assert f'joint q0: <limit velocity="0.436332"> rad/s in {URDF_PATH}' in msg
    assert "allow_beyond_rating = true" in msg


def test_the_override_lets_it_start_and_says_what_is_beyond(tmp_path: Path) -> None:
    cfg = load(_toml(tmp_path, "qd_limit_deg_s = 90\nqd_max_deg_s = 90\nallow_beyond_rating = true"))
    assert cfg.safety.allow_beyond_rating and cfg.safety.qd_max_deg_s == 90
    warning = beyond_rating(cfg)
    assert warning is not None and "90 deg/s, beyond the arm's rating" in warning and "q3 25" in warning
    # the override alone changes nothing; within the rating nothing is beyond it
    assert beyond_rating(load(_toml(tmp_path, "allow_beyond_rating = true"))) is None
    assert beyond_rating(load(_toml(tmp_path, "qd_max_deg_s = 20"))) is None
    # qd_max above the (default 25) qd_limit stays refused: the message says to raise both
    with pytest.raises(ConfigError, match=r"must be in \(0, 25\] \(safety.qd_limit_deg_s\), not 90: raise"):
        load(_toml(tmp_path, "qd_max_deg_s = 90\nallow_beyond_rating = true"))


def test_the_rating_comes_from_the_configured_urdf(tmp_path: Path) -> None:
    text = URDF_PATH.read_text(encoding="utf-8").replace(f'velocity="{math.radians(25.0)!r}"', 'velocity="0.2"')
    (tmp_path / "slow.urdf").write_text(text, encoding="utf-8")  # 11.46 deg/s
    with pytest.raises(ConfigError, match=r"qd_max_deg_s = 25 deg/s is above the arm's rating, 11.4592 deg/s"):
        load(_toml(tmp_path, 'qd_max_deg_s = 25\n[robot]\nurdf = "slow.urdf"'))
    assert load(_toml(tmp_path, 'qd_max_deg_s = 10\nqd_limit_deg_s = 10\n[robot]\nurdf = "slow.urdf"'))
    (tmp_path / "unrated.urdf").write_text(text.replace('velocity="0.2"', ""), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"robot.urdf: .*unrated.urdf: joint 'q0': the rated speed"):
        load(_toml(tmp_path, '[robot]\nurdf = "unrated.urdf"'))
    # arm7's own rating (1.2 rad/s = 68.8 deg/s) admits 25 deg/s
    assert load(ROOT / "examples" / "arm7" / "config.toml").safety.qd_max_deg_s == 25.0


def test_jamesd_exits_2_on_a_speed_above_the_rating(tmp_path: Path) -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "jamesd.cli", "--print-config", "--config",
                        str(_toml(tmp_path, "qd_limit_deg_s = 90\nqd_max_deg_s = 90"))],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "qd_max_deg_s = 90 deg/s is above the arm's rating, 25 deg/s" in r.stderr, r.stderr


def test_jamesd_with_the_override_starts_and_warns_about_the_rating(tmp_path: Path) -> None:
    import subprocess
    import sys

    from tests.zenoh_helpers import endpoint, free_port

    site = _toml(tmp_path, "qd_limit_deg_s = 90\nqd_max_deg_s = 90\nallow_beyond_rating = true")
    r = subprocess.run([sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--no-status", "--config",
                        str(site), "--zenoh-listen", endpoint(free_port()), "--duration", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    warning = [ln for ln in r.stderr.splitlines() if "WARNING" in ln and "rating" in ln]
    assert warning and "joint speeds up to 90 deg/s, beyond the arm's rating" in warning[0], r.stderr
