"""A 10 kHz target flood over Zenoh (wall clock, `jamesd --virtual` subprocess, publishers on loopback): a
property of the Zenoh carrier — the daemon's target subscriber validates every sample as it arrives and keeps
only the newest valid one, which the loop takes once per tick. The other target faults (garbage,
out-of-workspace, a publisher that disappears) are tests/faults/test_target_faults.py (simulated time)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from jamesd.io.recorder import read_states
from jamesd_client import ArmClient
from tests.e2e_helpers import (
    TargetStreamer,
    assert_commands_safe,
    assert_motion_safe,
    assert_wire_safe,
    moving_target,
    read_can_log,
    start_daemon,
)

FLOOD_HZ = 10_000.0
FLOOD_S = 3.0
MIN_FLOOD_HZ = 2_000.0  # 20 targets per 10 ms tick at least


@pytest.fixture(scope="module")
def flood(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    rec = tmp_path_factory.mktemp("flood") / "rec"
    d = start_daemon("--duration", "120", record=rec)
    streamer = TargetStreamer(d.client, moving_target)
    live: list[dict[str, Any]] = []
    info: dict[str, Any] = {"record": rec}
    try:
        assert d.client.wait_connected(10.0)
        streamer.start()
        live.extend(d.client.states(2.0))
        streamer.stop()  # the flood is the only target source from here on
        pub = ArmClient((d.endpoint,))
        try:
            assert pub.wait_connected(10.0)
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
            live.extend(d.client.states(1.5))
            info["after"] = live[-1]
        finally:
            pub.close()
        info["rc"], _secs = d.terminate()
        info["stderr"] = d.stderr
    finally:
        if streamer.is_alive():
            streamer.stop()
        d.close()
    return info


def test_a_10khz_target_flood_keeps_the_period_and_the_newest_target(flood: dict[str, Any]) -> None:
    """A flood costs no queue, the loop keeps its period, the newest flood target is followed."""
    x = flood
    # a flood is many targets per tick; a loaded host slows this publisher (measured 4.7 kHz at a load of 10)
    assert x["sent"] / x["seconds"] > MIN_FLOOD_HZ, f"only {x['sent'] / x['seconds']:.0f} targets/s published"
    assert x["rc"] == 0, x["stderr"][-2000:]
    states = list(read_states(x["record"]))
    assert all(s["mode"] == "active" and not s["faults"] for s in states)
    before, after = x["before"], x["after"]
    ticks = after["tick"] - before["tick"]
    lost = after["skipped"] - before["skipped"]
    # the publisher shares this 2-core machine; a flood costs the daemon's Zenoh threads CPU too, and since every
    # sample is validated in Zenoh's callback, GIL time (measured without the RT setup, as here: 16–20 % of the
    # periods lost at a load average of 6; 5–15 % before, when only one sample per tick was decoded; with the RT
    # setup a 10 kHz garbage flood lost none, benchmarks/target_flood.py); the loop survives it with no fault and no
    # queue (the bound only catches a loop that stalls)
    assert lost <= 0.5 * ticks, f"{lost} of {ticks} periods lost during the flood"
    print(f"flood: {x['sent'] / x['seconds']:.0f} targets/s, {lost} of {ticks} periods lost")
    taken = after["targets"] - before["targets"]
    # each valid one counted on arrival (the streamer's last few may arrive after `before`); the newest of each
    # tick is followed
    assert taken <= x["sent"] + 5
    assert after["target_seq"] >= 1_000_000  # the flood's targets were followed
    assert_commands_safe(states)
    frames = read_can_log(x["record"] / "can.log")
    assert_wire_safe(frames)
    assert_motion_safe(frames)
