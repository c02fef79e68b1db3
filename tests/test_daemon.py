"""The daemon in-process on the virtual bus: an internal error in the tick stops the arm like a fault."""

from __future__ import annotations

import dataclasses

import pytest

from jamesd.config import Config, ZenohConfig
from jamesd.daemon import EXIT_FAULT, Daemon, Mode, RunOptions
from tests.e2e_helpers import weights_args
from tests.zenoh_helpers import endpoint, free_port


@pytest.fixture
def cfg() -> Config:
    c = Config()
    w = weights_args()
    planner = dataclasses.replace(c.planner, weights=w[1]) if w else c.planner
    return dataclasses.replace(c, zenoh=ZenohConfig(listen=(endpoint(free_port()),)), planner=planner,
                               loop=dataclasses.replace(c.loop, realtime=False, status_interval_s=0.0))


def test_internal_error_in_the_tick_stops_the_arm_and_exits_3(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    d = Daemon(cfg, RunOptions(virtual=True, duration_s=5.0, fault_linger_s=0.2))
    calls = {"n": 0}

    def broken_fk_jac(q):  # the kinematics fails after a second of healthy ticks
        calls["n"] += 1
        if calls["n"] > 100:
            raise RuntimeError("simulated bug")
        return real(q)

    try:
        d.configure()
        d.activate()
        real = d.kin.fk_jac_floats  # the tick's kinematics call
        monkeypatch.setattr(d.kin, "fk_jac_floats", broken_fk_jac)
        d._loop()
        assert d.mode == Mode.FAULT
        assert d.exit_status == EXIT_FAULT
        assert any("internal error: RuntimeError: simulated bug" in f for f in d.faults)
        assert not d.driver.enabled  # stopped: zero velocity, idle, PWM off
        assert d.clock.stats.count < 200  # it did not run to the duration
    finally:
        d.shutdown()
    assert d.mode == Mode.FINALIZED
