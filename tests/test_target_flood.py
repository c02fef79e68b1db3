"""Invalid targets cannot drown valid ones: validated as they arrive, only valid targets are kept for the loop.

Valid targets at 30 Hz interleaved with another publisher's garbage at 500 Hz and 10 kHz, in arrival order
between the ticks: every valid target is followed (the state echoes its ``seq``: newest-valid-wins, and two valid
ones never fall in one tick here), every garbage payload is counted, per reason in ``rejected_by``. On simulated
time through :class:`jamesd.io.link.LocalLink` (which validates on arrival, as the Zenoh subscriber's callback
does), and through the Zenoh carrier itself on loopback (a publisher in its own process).
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from jamesd.config import ZenohConfig
from jamesd.io.zenoh import ZenohIO
from jamesd.messages import REASONS, encode_target
from jamesd.sim import Simulation
from tests.sim_helpers import config
from tests.zenoh_helpers import endpoint, free_port

ROOT = Path(__file__).resolve().parents[1]
VALID_HZ = 30.0
POINTS = (np.array([0.20, -0.20, -0.10]), np.array([0.17, -0.21, -0.14]))
GARBAGE = [b"\xc1garbage", msgpack.packb({"p": [math.nan, 0.0, 0.0]}), msgpack.packb({"p": [0.1, 0.2]}),
           msgpack.packb({"p": [0.1, 0.2, 0.3], "x": 1}), msgpack.packb({"p": [9.0, 0.0, 0.0]}), bytes(2048),
           msgpack.packb([1, 2, 3]), msgpack.packb({"p": "0.1,0.2,0.3"}), msgpack.packb({})]
GARBAGE_REASONS = {"not_msgpack", "non_finite", "bad_length", "unknown_key", "out_of_range", "too_large",
                   "not_map", "bad_type", "missing_key"}


def _arrivals(seconds: float, garbage_hz: float) -> list[tuple[float, int]]:
    """(time, kind) of every arrival in ``seconds``: kind k >= 0 a valid target with seq k+1, -1 garbage."""
    ev = [(k / VALID_HZ + 0.001, k) for k in range(int(seconds * VALID_HZ))]
    ev += [(j / garbage_hz, -1) for j in range(int(seconds * garbage_hz))]
    return sorted(ev)


@pytest.mark.parametrize("garbage_hz", [500.0, 10_000.0])
def test_on_simulated_time_every_valid_target_is_followed_and_every_garbage_payload_counted(garbage_hz: float
                                                                                             ) -> None:
    seconds = 3.0
    events = _arrivals(seconds, garbage_hz)
    pending = iter(events)
    nxt = next(pending)
    sent = {"valid": 0, "garbage": 0}
    followed: set[int] = set()

    def deliver(sim: Simulation) -> None:  # everything that arrived since the previous tick, in arrival order
        nonlocal nxt
        while nxt is not None and nxt[0] <= sim.t:
            _, kind = nxt
            if kind >= 0:
                sim.target(POINTS[kind % 2], seq=kind + 1)
                sent["valid"] += 1
            else:
                sim.payload(GARBAGE[sent["garbage"] % len(GARBAGE)])
                sent["garbage"] += 1
            nxt = next(pending, None)

    with Simulation(config()) as sim:
        for _ in range(round((seconds + 0.1) / sim.period_s)):
            deliver(sim)
            sim.step()
            followed.add(sim.state["target_seq"])
        last = sim.state
    assert sent["valid"] == 90 and sent["garbage"] == int(seconds * garbage_hz)
    assert followed >= set(range(1, sent["valid"] + 1))  # every valid target echoed by the state
    assert last["targets"] == sent["valid"]
    assert last["rejected"] == sent["garbage"] and sum(last["rejected_by"].values()) == sent["garbage"]
    assert set(last["rejected_by"]) == GARBAGE_REASONS and set(last["rejected_by"]) <= set(REASONS)
    assert last["mode"] == "active" and last["faults"] == [] and last["target_seq"] == sent["valid"]
    assert last["err"] < 0.05  # and the arm went after them (it alternates between two points 5 cm apart)


def test_garbage_after_a_valid_target_in_the_same_tick_does_not_hide_it() -> None:
    """The case the newest-sample ring lost: a valid target, then garbage, before the loop looks."""
    with Simulation(config()) as sim:
        sim.target(POINTS[0], seq=41)
        for g in GARBAGE:
            sim.payload(g)
        sim.step()
        st = sim.state
    assert st["target_seq"] == 41 and st["target"] == pytest.approx(POINTS[0].tolist())
    assert st["rejected"] == len(GARBAGE)


_PUBLISHER = textwrap.dedent("""
    import math, sys, time
    import msgpack, zenoh
    from jamesd_client import client_config
    from jamesd_client.messages import encode_target
    ep, garbage_hz, seconds = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    garbage = [b"\\xc1garbage", msgpack.packb({"p": [math.nan, 0.0, 0.0]}), msgpack.packb({"p": [0.1, 0.2]}),
               bytes(2048), msgpack.packb({"p": [9.0, 0.0, 0.0]})]
    s = zenoh.open(client_config((ep,)))
    pub = s.declare_publisher("flood/arm/target", congestion_control=zenoh.CongestionControl.BLOCK,
                              reliability=zenoh.Reliability.RELIABLE)
    while not pub.matching_status.matching:
        time.sleep(0.01)
    t0 = time.monotonic()
    nv = ng = 0
    while (t := time.monotonic() - t0) < seconds:
        while nv < t * 30.0:
            nv += 1
            pub.put(encode_target((0.20, -0.20, -0.10 - 0.0001 * nv), seq=nv))
        while ng < t * garbage_hz:
            pub.put(garbage[ng % len(garbage)])
            ng += 1
        time.sleep(0.0005)
    time.sleep(0.3)
    s.close()
    print(nv, ng, round(ng / (time.monotonic() - t0)))
""")


@pytest.mark.parametrize("garbage_hz", [500.0, 10_000.0])
def test_through_zenoh_every_valid_target_is_taken_and_every_garbage_payload_counted(garbage_hz: float) -> None:
    """The Zenoh carrier validates in its subscriber callback; the test polls it every 10 ms as the loop does."""
    ep = endpoint(free_port())
    io = ZenohIO(ZenohConfig(listen=(ep,), prefix="flood/arm"))
    taken: list[int] = []
    try:
        pub = subprocess.Popen([sys.executable, "-c", _PUBLISHER, ep, str(garbage_hz), "3.0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONPATH": str(ROOT)})
        next_poll = time.monotonic()
        while pub.poll() is None:
            if io.target.poll():
                taken.append(io.target.seq)
            next_poll += 0.01
            time.sleep(max(0.0, next_poll - time.monotonic()))
        if io.target.poll():
            taken.append(io.target.seq)
        out, err = pub.communicate(timeout=30)
        assert pub.returncode == 0, err
    finally:
        io.close()
    n_valid, n_garbage, rate = (int(v) for v in out.split())
    assert n_valid >= 80 and rate > 0.5 * garbage_hz, out  # (a loaded host slows the publisher down)
    t = io.target
    assert t.accepted == n_valid and t.rejected == n_garbage  # every payload counted, none lost (reliable, BLOCK)
    assert sum(t.rejected_by.values()) == n_garbage and set(t.rejected_by) == {
        "not_msgpack", "non_finite", "bad_length", "too_large", "out_of_range"}
    assert taken == sorted(taken) and taken[-1] == n_valid
    # newest-valid-wins: a valid target is missed only when a newer valid one arrived before the next poll
    assert len(set(range(1, n_valid + 1)) - set(taken)) == t.superseded
    assert t.superseded <= 0.1 * n_valid  # 33 ms apart, polled every 10 ms: rare (a late poll on a loaded host)


def test_a_valid_target_is_pending_until_the_loop_takes_it() -> None:
    ep = endpoint(free_port())
    io = ZenohIO(ZenohConfig(listen=(ep,), prefix="pend/arm"))
    try:
        assert io.target.offer(encode_target((0.2, -0.2, -0.1), seq=5))
        assert io.target.newest is None  # not yet: the loop takes it at its next poll, not mid-tick
        assert io.target.poll() and io.target.seq == 5 and not io.target.poll()
    finally:
        io.close()


def test_set_realtime_puts_the_callback_threads_on_sched_fifo() -> None:
    """With the loop on SCHED_FIFO, the threads that run the callbacks (and hold the GIL meanwhile) are too."""
    from jamesd_client import ArmClient

    ep = endpoint(free_port())
    io = ZenohIO(ZenohConfig(listen=(ep,), prefix="rt/arm"))
    threads = io._threads
    try:
        io.set_realtime(1)
        with ArmClient((ep,), prefix="rt/arm") as cl:
            assert cl.wait_connected(5.0)
            cl.send_target((0.2, -0.2, -0.1))
            cl.send_raw_target(b"garbage")
            end = time.monotonic() + 5.0
            while io.target.rejected < 1 and time.monotonic() < end:
                time.sleep(0.01)
        assert io.target.accepted == 1 and io.target.rejected == 1 and threads.elevated
        if threads.refused:
            pytest.skip("SCHED_FIFO not permitted here")
        assert all(os.sched_getscheduler(tid) == os.SCHED_FIFO for tid in threads.elevated)
    finally:
        io.close()
        for tid in threads.elevated:  # Zenoh's runtime outlives the session: give this process its threads back
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
