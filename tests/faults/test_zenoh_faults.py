"""Faults on the Zenoh side, end to end (`jamesd --virtual` subprocess, clients on loopback): a 10 kHz target
flood, garbage/NaN/out-of-range payloads and out-of-workspace targets mid-motion, and the target publisher that
disappears and comes back."""

from __future__ import annotations

import time
from typing import Any

import msgpack
import numpy as np
import pytest

from jamesd.client import ArmClient
from tests.faults.conftest import CENTRE, Outcome, assert_safe, moving_target, run_scenario

FLOOD_HZ = 10_000.0
FLOOD_S = 3.0


def _collect(d: Any, live: list[dict[str, Any]], seconds: float) -> None:
    live.extend(d.client.states(seconds))


@pytest.fixture(scope="module")
def flood(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    info: dict[str, Any] = {}

    def during(d: Any, live: list[dict[str, Any]]) -> None:
        _collect(d, live, 2.0)
        d.streamer.stop()  # the flood is the only target source from here on
        pub = ArmClient((d.endpoint,))
        try:
            assert pub.wait_connected(5.0)
            before = live[-1]
            n, t0 = 0, time.monotonic()
            while (now := time.monotonic()) - t0 < FLOOD_S:
                if n < (now - t0) * FLOOD_HZ:
                    pub.send_target(moving_target(now - t0) + np.array([0.0, 0.01, 0.0]), seq=1_000_000 + n)
                    n += 1
                    if n % 200 == 0:  # drain the state stream now and then (its buffer is bounded)
                        while (st := d.client.poll_state()) is not None:
                            live.append(st)
            info.update(sent=n, seconds=time.monotonic() - t0, before=before)
            _collect(d, live, 1.5)
            info["after"] = live[-1]
        finally:
            pub.close()

    out = run_scenario(tmp_path_factory.mktemp("flood"), during=during)
    out.extra.update(info)
    return out


def test_a_10khz_target_flood_keeps_the_period_and_the_newest_target(flood: Outcome) -> None:
    """The daemon's target subscriber keeps only the newest sample (RingChannel(1)) and reads it once per tick:
    a flood costs no queue, the loop keeps its period, the newest flood target is followed."""
    x = flood.extra
    assert x["sent"] / x["seconds"] > 0.5 * FLOOD_HZ, f"only {x['sent'] / x['seconds']:.0f} targets/s published"
    assert flood.rc == 0, flood.stderr[-2000:]
    states = flood.states
    assert all(s["mode"] == "active" and not s["faults"] for s in states)
    before, after = x["before"], x["after"]
    ticks = after["tick"] - before["tick"]
    lost = after["skipped"] - before["skipped"]
    # the publisher shares this 2-core machine; a flood costs the daemon's Zenoh threads CPU too (measured: 5–15 %
    # of the periods lost under a load average of 7); the loop survives it with no fault and no queue
    assert lost <= 0.25 * ticks, f"{lost} of {ticks} periods lost during the flood"
    flood.extra["lost_fraction"] = lost / ticks
    print(f"flood: {x['sent'] / x['seconds']:.0f} targets/s, {lost} of {ticks} periods lost")
    taken = after["targets"] - before["targets"]
    assert taken < x["sent"] and taken <= ticks + 1  # at most one per tick: the rest were superseded, not queued
    assert after["target_seq"] >= 1_000_000  # the flood's targets were followed
    assert_safe(flood)


BAD = [b"\xc1garbage", b"", msgpack.packb({"p": [float("nan"), 0.1, 0.1]}),
       msgpack.packb({"p": [0.1, float("inf"), 0.1]}), msgpack.packb({"p": [0.1, 0.2]}),
       msgpack.packb({"p": [7.0, 0.0, 0.0]}), msgpack.packb({"p": "0.1,0.2,0.3"}), bytes(2000)]
# valid messages beyond the arm's ≈0.43 m reach, forward-down then farther out the same way
OUT_OF_WORKSPACE = [np.array([0.3, -0.3, -0.9]), np.array([0.5, -0.5, -1.5])]


@pytest.fixture(scope="module")
def bad_targets(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    info: dict[str, Any] = {}

    def during(d: Any, live: list[dict[str, Any]]) -> None:
        _collect(d, live, 2.0)
        streamer = d.streamer
        streamer.paused.set()  # one payload per tick at most: the newest-sample channel would hide some
        _collect(d, live, 0.1)
        info["rejected_before"] = live[-1]["rejected"]
        for payload in BAD:
            d.client.send_raw_target(payload)
            _collect(d, live, 0.05)
        _collect(d, live, 0.3)
        info["rejected_after"] = live[-1]["rejected"]
        info["mode_after_bad"] = live[-1]["mode"]
        for k, p in enumerate(OUT_OF_WORKSPACE):
            d.client.send_target(p, seq=900 + k)
            _collect(d, live, 3.0)
        info["end"] = live[-1]

    out = run_scenario(tmp_path_factory.mktemp("bad"), during=during)
    out.extra.update(info)
    return out


def test_garbage_nan_and_out_of_range_targets_are_rejected_counted_and_ignored(bad_targets: Outcome) -> None:
    x = bad_targets.extra
    assert x["rejected_after"] - x["rejected_before"] == len(BAD)
    assert x["mode_after_bad"] == "active"
    assert bad_targets.rc == 0, bad_targets.stderr[-2000:]


def test_out_of_workspace_targets_are_approached_within_the_limits(bad_targets: Outcome) -> None:
    """Valid messages the arm cannot reach: followed as far as the joint limits and the reach allow, never beyond."""
    end = bad_targets.extra["end"]
    assert end["mode"] == "active" and end["target_seq"] == 901 and not end["faults"]
    assert end["err"] > 1.0  # 1.7 m away: not reachable, and the daemon did not pretend
    states = bad_targets.states
    assert all(s["mode"] == "active" for s in states)
    assert_safe(bad_targets)


@pytest.fixture(scope="module")
def peer(tmp_path_factory: pytest.TempPathFactory) -> Outcome:
    info: dict[str, Any] = {}

    def during(d: Any, live: list[dict[str, Any]]) -> None:
        d.streamer.stop()  # this scenario publishes from its own, separate sessions
        a = ArmClient((d.endpoint,))
        assert a.wait_connected(5.0)
        for k in range(100):  # 2 s of a moving target from publisher A
            a.send_target(moving_target(0.02 * k), seq=k + 1)
            _collect(d, live, 0.02)
        last = moving_target(0.02 * 99)
        a.close()  # publisher A's process disappears (session closed, no goodbye on the target key)
        t_gone = len(live)
        _collect(d, live, 3.0)
        info.update(t_gone=t_gone, last=last)
        b = ArmClient((d.endpoint,))  # a publisher comes back
        assert b.wait_connected(5.0)
        info["t_back"] = len(live)
        b.send_target(CENTRE, seq=500)
        _collect(d, live, 4.0)
        b.close()

    out = run_scenario(tmp_path_factory.mktemp("peer"), during=during)
    out.extra.update(info)
    return out


def test_publisher_disappears_the_last_target_holds_and_a_returning_one_is_followed(peer: Outcome) -> None:
    x = peer.extra
    gone = peer.live[x["t_gone"]:x["t_back"]]
    assert len(gone) > 200
    assert all(s["mode"] == "active" and s["target_seq"] == 100 for s in gone)
    assert np.allclose(gone[-1]["target"], x["last"])
    tail = np.array([s["x"] for s in gone[-50:]])
    assert np.ptp(tail, axis=0).max() < 0.003  # the arm came to rest at the last target
    back = peer.live[x["t_back"]:]
    assert back[-1]["target_seq"] == 500 and back[-1]["err"] < 0.01
    assert peer.rc == 0
    assert_safe(peer)
