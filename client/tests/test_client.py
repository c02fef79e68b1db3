"""ArmClient against a stand-in daemon on loopback: reach() echoes this target by seq, unreachable, timeouts."""

from __future__ import annotations

import time

import pytest
from conftest import FakeDaemon, free_endpoint

from jamesd_client import ArmClient, MessageError, UnreachableTarget

TARGET = (0.20, -0.20, -0.10)


def test_reach_returns_the_first_state_of_this_target_within_tolerance(daemon: FakeDaemon) -> None:
    with ArmClient((daemon.endpoint,)) as arm:
        assert arm.wait_connected(5.0)
        t0 = time.monotonic()
        st = arm.reach(TARGET, tol_m=0.01, timeout_s=10.0)
        assert st["target_seq"] == daemon.seq and st["target"] == pytest.approx(TARGET)
        assert st["err"] <= 0.01
        assert time.monotonic() - t0 > 0.1  # the hand had 0.1 m to go at 0.5 m/s: not the first state seen


def test_reach_skips_states_that_still_follow_an_earlier_target(daemon: FakeDaemon) -> None:
    with ArmClient((daemon.endpoint,)) as arm:
        assert arm.wait_connected(5.0)
        arm.reach(TARGET, timeout_s=10.0)
        time.sleep(0.1)  # states of the reached first target pile up in the client's buffer
        st = arm.reach((0.12, -0.21, -0.18), timeout_s=10.0)
        assert st["target"] == pytest.approx((0.12, -0.21, -0.18)) and st["err"] <= 0.01


def test_an_unreachable_target_raises_unreachable_target(daemon: FakeDaemon) -> None:
    daemon.reachable = False
    with ArmClient((daemon.endpoint,)) as arm:
        assert arm.wait_connected(5.0)
        with pytest.raises(UnreachableTarget, match="not reachable inside the joint limits") as exc:
            arm.reach((0.4, 0.0, 0.3), timeout_s=5.0)
        assert exc.value.seq == daemon.seq and exc.value.state["reachable"] is False


def test_a_held_daemon_times_out_and_says_so(daemon: FakeDaemon) -> None:
    daemon.held = True
    with ArmClient((daemon.endpoint,)) as arm:
        assert arm.wait_connected(5.0)
        with pytest.raises(TimeoutError, match="held"):
            arm.reach(TARGET, timeout_s=0.5)


def test_without_a_daemon_reach_times_out_naming_the_key() -> None:
    with ArmClient((free_endpoint(),)) as arm:
        assert not arm.wait_connected(0.2)
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match="no jamesd subscribed to james/arm/target"):
            arm.reach(TARGET, timeout_s=0.5)
        assert time.monotonic() - t0 < 3.0


def test_a_bad_target_is_refused_before_it_leaves(daemon: FakeDaemon) -> None:
    with ArmClient((daemon.endpoint,)) as arm:
        assert arm.wait_connected(5.0)
        with pytest.raises(MessageError, match="non_finite"):
            arm.reach((float("nan"), 0.0, 0.0))
        with pytest.raises(MessageError, match="out_of_range"):
            arm.send_target((9.0, 0.0, 0.0))
