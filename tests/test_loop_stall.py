"""A loop stall (the process not scheduled for several periods) stops the arm; the feedback watchdog cannot see one.

On simulated time a stall is the clock jumping forward between two ticks (``sim.time.sleep``), with the emulated
boards and arm running through it as a real arm would: the feedback is fresh again at the next tick. One
wall-clock test stops a real ``jamesd --virtual`` with SIGSTOP, as a loaded machine without real-time scheduling
does.
"""

from __future__ import annotations

import dataclasses
import signal
import time

import numpy as np
import pytest

from jamesd.config import Config, ConfigError, validate
from jamesd.sim import Simulation
from tests.e2e_helpers import start_daemon

TARGET = (0.20, -0.20, -0.10)


def _cfg(**loop: float) -> Config:
    cfg = Config()
    return dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, **loop))


def _moving(sim: Simulation) -> None:
    sim.target(TARGET, seq=1)
    sim.run(0.5)
    st = sim.state
    assert st["mode"] == "active" and max(abs(v) for v in st["qd_cmd"]) > 1.0  # the arm is moving


def test_a_stall_beyond_max_stall_periods_stops_the_arm_and_says_why() -> None:
    with Simulation() as sim:
        _moving(sim)
        sim.time.sleep(0.030)  # 3 more periods without a tick: 40 ms between two ticks > 3 x 10 ms
        sim.step()
        st = sim.state
        assert st["mode"] == "fault" and st["qd_cmd"] == [0.0] * 4
        assert len(st["faults"]) == 1
        assert st["faults"][0].startswith("loop stall: 40.0 ms between two ticks (4.0 periods of 10 ms; limit "
                                          "loop.max_stall_periods = 3)")
        assert sim.daemon.exit_status == 3
        q0 = np.array(st["q"])
        sim.run(1.0)  # stopped: the joints come to rest where they are; the loop ends after the fault's linger
        assert sim.finished
        last = sim.states()[-1]
        assert last["mode"] == "fault" and np.abs(np.array(last["qd"])).max() < 0.5
        assert np.abs(np.array(last["q"]) - q0).max() < 1.0
        assert sim.daemon.loop_summary()["max_gap_us"] == pytest.approx(40_000.0)


def test_a_stall_within_the_bound_only_counts_skipped_periods() -> None:
    with Simulation() as sim:
        _moving(sim)
        sim.time.sleep(0.020)  # 2 periods skipped: 30 ms between two ticks, exactly the bound
        sim.step()
        sim.run(0.2)
        st = sim.state
        assert st["mode"] == "active" and st["faults"] == [] and st["skipped"] == 2
        assert sim.daemon.loop_summary()["max_gap_us"] == pytest.approx(30_000.0)


def test_the_feedback_watchdog_alone_misses_a_stall_which_a_larger_bound_lets_through() -> None:
    """With a generous ``loop.max_stall_periods`` a 60 ms stall is no fault at all: after it the boards' feedback
    is fresh (the reason the stall check exists), and the arm goes on reaching the target."""
    with Simulation(_cfg(max_stall_periods=10)) as sim:
        _moving(sim)
        sim.time.sleep(0.050)
        sim.step()
        st = sim.run_until(lambda s: s["err"] is not None and s["err"] < 0.01, timeout_s=10.0)
        assert st is not None and st["mode"] == "active" and st["faults"] == [] and st["skipped"] == 5


def test_a_stall_while_held_stops_the_arm_too() -> None:
    with Simulation() as sim:
        _moving(sim)
        sim.command("hold")
        sim.run(0.1)
        assert sim.state["held"]
        sim.time.sleep(0.1)
        sim.step()
        assert sim.state["mode"] == "fault" and sim.state["faults"][0].startswith("loop stall: 110.0 ms")


@pytest.mark.parametrize("bad", [1.0, 1.9, 0.0, -3.0, 5000.0])
def test_max_stall_periods_must_allow_a_skipped_period(bad: float) -> None:
    with pytest.raises(ConfigError, match=r"loop\.max_stall_periods"):
        validate(_cfg(max_stall_periods=bad))


def test_jamesd_stopped_by_sigstop_faults_with_exit_3() -> None:
    """The user's path: `jamesd --virtual` not scheduled for 1.5 s (SIGSTOP/SIGCONT) stops the arm, exit 3. The
    bound is 50 periods (0.5 s) here, not the default 3: this shared test machine stalls for tens of ms on its own."""
    d = start_daemon("--max-stall-periods", "50")  # over the test helpers' lenient bound (the last one counts)
    try:
        d.proc.send_signal(signal.SIGSTOP)
        time.sleep(1.5)
        d.proc.send_signal(signal.SIGCONT)
        rc = d.wait_exit(60.0)
    finally:
        d.close()
    assert rc == 3, d.stderr
    assert "FAULT: loop stall: " in d.stderr and "limit loop.max_stall_periods = 50)" in d.stderr, d.stderr
    gap_ms = float(d.stderr.split("FAULT: loop stall: ")[1].split(" ms")[0])
    assert gap_ms >= 1400.0
