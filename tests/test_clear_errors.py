"""Clear errors instead of surprises (issue 16): what a user types wrong gets a message saying what works.

Usage errors exit with status 2 and name the option; most are checked before anything is opened, so these run the
real command line in-process (``jamesd.cli.main``); one wall-clock test starts a second ``jamesd`` on a taken
endpoint.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jamesd import cli, plot
from jamesd.analysis import load_recording
from jamesd.compose import periods_for
from jamesd.config import ZenohConfig
from jamesd.io.zenoh import ZenohIO, ZenohSetupError
from jamesd.planner import network
from tests.e2e_helpers import LOADED_HOST, start_daemon
from tests.recording_helpers import write_synthetic
from tests.zenoh_helpers import endpoint, free_port

ROOT = Path(__file__).resolve().parents[1]


# -- --period-ms ------------------------------------------------------------------------------------------------
def test_the_help_names_the_periods_the_packaged_weights_work_with() -> None:
    dt = network.load(network.DEFAULT_WEIGHTS).dt
    ok = periods_for(dt)
    assert ok == [20.0, 10.0, 5.0]
    assert cli.PACKAGED_PERIODS == "5, 10 or 20" and f"dt = {dt * 1e3:g} ms" in cli.build_parser().format_help()


@pytest.mark.parametrize("period", ["7", "8", "12.5"])
def test_a_period_that_does_not_divide_the_planner_step_is_a_usage_error(
        period: str, caplog: pytest.LogCaptureFixture) -> None:
    rc = cli.main(["--virtual", "--no-rt", "--no-status", "--duration", "1", "--period-ms", period,
                   "--zenoh-listen", endpoint(free_port())])
    assert rc == 2
    msg = caplog.text
    assert f"loop period {period} ms does not divide the planner step dt = 20 ms" in msg
    assert "use --period-ms (or [loop] period_ms) 20, 10, 5" in msg


@pytest.mark.parametrize("period", ["4", "25"])
def test_a_period_outside_5_to_20_ms_is_a_usage_error(period: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--virtual", "--period-ms", period]) == 2
    assert "loop.period_ms: must be within 5..20 ms" in capsys.readouterr().err


def test_periods_for_a_planner_step() -> None:
    assert periods_for(0.030) == [15.0, 10.0, 7.5, 6.0, 5.0]
    assert periods_for(0.040) == [20.0, 10.0, 8.0, 5.0]  # 40/3 ms cannot be typed exactly: left out
    assert periods_for(0.003) == []


# -- CAN interface and channel ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "says"), [
    (["--can-interface", "udp_multicast"], "--can-interface udp_multicast needs its channel: --can-channel CH"),
    (["--can-interface", "udp_multicast", "--can-channel", "10.1.2.3"], "'10.1.2.3' is not an IP multicast group"),
    (["--can-interface", "udp_multicast", "--can-channel", "can0"], "e.g. 239.74.163.2"),
    (["--can-interface", "pcan"], "--can-interface pcan needs its channel: --can-channel CH (or [can] channel), "
                                  "e.g. PCAN_USBBUS1"),
])
def test_an_interface_without_its_channel_says_what_is_missing(args: list[str], says: str,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*args, "--no-rt"]) == 2
    err = capsys.readouterr().err
    assert says in err, err
    assert "lookup" not in err


@pytest.mark.parametrize("args", [["--can-interface", "udp_multicast", "--can-channel", "239.74.163.2"],
                                  ["--can-interface", "udp_multicast", "--can-channel", "ff15::1"],
                                  ["--can-interface", "pcan", "--can-channel", "PCAN_USBBUS1"],
                                  ["--can-interface", "socketcand"], ["--can", "can1"]])
def test_good_interface_channel_pairs_pass(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([*args, "--print-config"]) == 0
    capsys.readouterr()


# -- a taken endpoint -------------------------------------------------------------------------------------------
def test_a_taken_endpoint_is_named_with_the_option_that_changes_it() -> None:
    ep = endpoint(free_port())
    first = ZenohIO(ZenohConfig(listen=(ep,)))
    try:
        with pytest.raises(ZenohSetupError) as exc:
            ZenohIO(ZenohConfig(listen=(ep,)))
    finally:
        first.close()
    msg = str(exc.value)
    assert msg.startswith(f"the Zenoh endpoint {ep} is already in use")
    assert "--zenoh-listen ENDPOINT" in msg and ".rs:" not in msg and "/root/" not in msg


def test_a_second_jamesd_on_the_same_endpoint_says_which_and_exits_1() -> None:
    d = start_daemon()
    try:
        r = subprocess.run([sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", *LOADED_HOST, "--no-status",
                            "--duration", "1", "--zenoh-listen", d.endpoint], capture_output=True, text=True,
                           timeout=120)
    finally:
        d.close()
    assert r.returncode == 1, r.stderr
    assert f"the Zenoh endpoint {d.endpoint} is already in use" in r.stderr and "--zenoh-listen" in r.stderr
    assert ".rs:" not in r.stderr


# -- usage and help ---------------------------------------------------------------------------------------------
def test_the_usage_lists_the_recording_tools(capsys: pytest.CaptureFixture[str]) -> None:
    usage = cli.build_parser().format_usage()
    for tool in cli.TOOLS:
        assert re.search(rf"\b{tool}\b", usage), (tool, usage)
    with pytest.raises(SystemExit) as exc:
        cli.main(["--no-such-option"])
    assert exc.value.code == 2 and "jamesd plot DIR | replay DIR | export DIR OUT.mcap | decode LOG" in \
        capsys.readouterr().err


@pytest.mark.parametrize("tool", cli.TOOLS)
def test_every_tool_of_the_usage_answers_help(tool: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main([tool, "--help"])
    assert exc.value.code == 0 and f"jamesd {tool}" in capsys.readouterr().out


# -- the README's fig-7 command and the tracked figures ---------------------------------------------------------
def test_the_readme_never_tells_to_overwrite_the_tracked_figures_without_overwrite() -> None:
    for text in ((ROOT / "README.md").read_text(encoding="utf-8"),
                 (ROOT / "examples" / "fig7_virtual.py").read_text(encoding="utf-8")):
        for m in re.finditer(r"fig7_virtual\.py[^`\n]*", text):
            if "docs/figures" in m.group(0):
                assert "--overwrite" in m.group(0), m.group(0)


def test_fig7_example_refuses_to_replace_figures_without_overwrite(tmp_path: Path) -> None:
    figs = tmp_path / "figures"
    figs.mkdir()
    (figs / "fig7_path.png").write_bytes(b"tracked")
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "fig7_virtual.py"), "--record", str(tmp_path / "r"),
                        "--figures", str(figs)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "add --overwrite" in r.stderr and "fig7_path.png" in r.stderr, r.stderr
    assert (figs / "fig7_path.png").read_bytes() == b"tracked" and not (tmp_path / "r").exists()


# -- plots of a recording without targets -----------------------------------------------------------------------
def test_plots_of_a_recording_without_targets_say_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = write_synthetic(tmp_path / "held", ticks=100, first_target_tick=1000)
    assert plot.main([str(d), "--quiet"]) == 0
    assert f"note: {plot.NO_TARGET}" in capsys.readouterr().out
    rec = load_recording(d)
    assert not plot.has_targets(rec)
    f7, f8, f9 = plot.fig7(rec), plot.fig8(rec), plot.fig9(rec)
    assert "no target in this recording" in f7.axes[0].get_title()
    for f in (f8, f9):
        assert plot.NO_TARGET_TITLE in f.get_suptitle()
        assert f.axes[-1].get_xlabel() == "time since the start (no target) [s]"
    assert all(ln.get_label() != "target (desired)" for a in f8.axes for ln in a.get_lines())
    lo, hi = f8.axes[0].get_ylim()
    assert hi - lo >= plot.MIN_SPAN_M - 1e-12  # a still hand is drawn still, not stretched over the axis


def test_plots_with_targets_keep_their_labels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = write_synthetic(tmp_path / "run")
    assert plot.main([str(d), "--quiet"]) == 0
    assert "note:" not in capsys.readouterr().out
    f8 = plot.fig8(load_recording(d))
    assert f8.axes[-1].get_xlabel() == "time since the first target [s]"
    assert plot.NO_TARGET_TITLE not in f8.get_suptitle()
    assert np.isfinite(f8.axes[0].get_ylim()).all()
