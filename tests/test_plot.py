"""`jamesd plot`: the paper's Fig. 7-9 from a recording (synthetic recordings in the daemon's file format)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from jamesd import plot
from jamesd.analysis import load_recording
from jamesd.cli import main as cli_main
from jamesd.config import Config
from tests.recording_helpers import TARGETS, write_synthetic

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def rec_dir(tmp_path):
    return write_synthetic(tmp_path / "run")


def _png_size(path):
    import matplotlib.image as mpimg

    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    return mpimg.imread(path).shape


def test_jamesd_plot_writes_three_readable_pngs_in_the_default_directory(rec_dir, capsys):
    assert cli_main(["plot", str(rec_dir)]) == 0
    out = capsys.readouterr().out
    for name in plot.FIGURES:
        p = rec_dir / "plots" / name
        h, w, _ = _png_size(p)
        assert w >= 700 and h >= 600, (name, w, h)
        assert f"wrote {p}" in out
    assert "target 1 (+0.250, -0.200, -0.100) m" in out  # the summary


def test_out_directory_and_console_script(rec_dir, tmp_path):
    out = tmp_path / "figs"
    r = subprocess.run([sys.executable, "-m", "jamesd.cli", "plot", str(rec_dir), "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(plot.FIGURES)
    assert not (rec_dir / "plots").exists()


def test_fig9_draws_limits_and_saturation(rec_dir):
    rec = load_recording(rec_dir)
    fig = plot.fig9(rec)
    axes = np.array(fig.axes).reshape(4, 2)
    cfg = Config()
    qd_max = cfg.safety.qd_max_deg_s
    for i, joint in enumerate(cfg.robot.joints):
        hlines = {float(ln.get_ydata()[0]) for ln in axes[i, 0].get_lines() if len(set(ln.get_ydata())) == 1}
        assert {joint.q_min, joint.q_max} <= hlines
        lo, hi = axes[i, 0].get_ylim()
        assert lo <= joint.q_min and hi >= joint.q_max
        vlines = {float(ln.get_ydata()[0]) for ln in axes[i, 1].get_lines() if len(set(ln.get_ydata())) == 1}
        assert {qd_max, -qd_max} <= vlines
        # the commanded rate is drawn and never beyond the saturation lines; the measured one is (30 deg/s peak)
        labels = {ln.get_label(): ln for ln in axes[i, 1].get_lines()}
        assert np.nanmax(np.abs(labels["commanded (safe)"].get_ydata())) <= qd_max
    raw = {ln.get_label(): ln for ln in axes[0, 1].get_lines()}["measured, per tick"]
    assert np.nanmax(np.abs(raw.get_ydata())) > 25


def test_fig7_shows_each_target_once_and_the_path(rec_dir):
    fig = plot.fig7(load_recording(rec_dir))
    ax = fig.axes[0]
    texts = [t.get_text().strip() for t in ax.texts]
    assert texts == ["1", "2"]
    (path,) = [ln for ln in ax.get_lines() if ln.get_label() == "hand (measured)"]
    xs, ys, _zs = path.get_data_3d()
    assert len(xs) == 300
    assert np.hypot(xs[-1] - TARGETS[1][0], ys[-1] - TARGETS[1][1]) < 0.01


def test_fig8_has_positions_and_velocities_for_xyz(rec_dir):
    fig = plot.fig8(load_recording(rec_dir))
    assert [a.get_ylabel() for a in fig.axes] == ["x [m]", "dx/dt [m/s]", "y [m]", "dy/dt [m/s]", "z [m]",
                                                  "dz/dt [m/s]"]
    tgt = next(ln for ln in fig.axes[0].get_lines() if ln.get_label() == "target (desired)")
    assert set(np.round(tgt.get_ydata()[~np.isnan(tgt.get_ydata())], 3)) == {TARGETS[0][0], TARGETS[1][0]}


def test_no_active_tick_is_a_clear_error(tmp_path, capsys):
    d = write_synthetic(tmp_path / "idle", ticks=20, active=False)
    assert plot.main([str(d)]) == 1
    assert "no tick in which the daemon was active" in capsys.readouterr().err


def test_not_a_recording_names_the_missing_file(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert cli_main(["plot", str(tmp_path / "empty")]) == 1
    err = capsys.readouterr().err
    assert "config.toml" in err and "missing" in err


def test_without_matplotlib_says_how_to_install(rec_dir, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import fails as if not installed
    assert plot.main([str(rec_dir)]) == 1
    assert "pip install 'jamesd[plot]'" in capsys.readouterr().err
    assert not (rec_dir / "plots").exists()


def test_moving_mean_is_centred_and_keeps_constants():
    a = np.zeros(11)
    a[5] = 5.0
    m = plot.moving_mean(a, 5)
    assert np.allclose(m[3:8], 1.0) and m[2] == 0.0 and m[8] == 0.0
    c = np.full((7, 2), 3.0)
    assert np.allclose(plot.moving_mean(c, 4), 3.0)  # the ends shrink the window instead of padding zeros
