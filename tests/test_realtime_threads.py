"""The daemon's real-time setup reaches Zenoh's own threads (not only the loop and the callbacks' threads).

A target passes 3–4 of Zenoh's runtime threads between the socket and the callback; on SCHED_OTHER each wake-up
waits behind whatever else runs on the host (the put → callback tail in benchmarks/latency.py). These tests check the
mechanism (which threads, which policy), not the timing: that lives in the benchmark.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time

import pytest

from jamesd.config import ZenohConfig
from jamesd.io.zenoh import ZENOH_RUNTIME_THREAD, ZenohIO
from jamesd.loop import process_threads, set_thread_fifo
from jamesd_client import ArmClient
from tests.zenoh_helpers import endpoint, free_port


def _zenoh_threads() -> dict[int, str]:
    return {tid: name for tid, name in process_threads().items() if ZENOH_RUNTIME_THREAD.fullmatch(name)}


def test_process_threads_lists_this_thread_by_its_native_id() -> None:
    threads = process_threads()
    assert threading.get_native_id() in threads


def test_set_thread_fifo_on_a_thread_that_is_gone_says_so() -> None:
    assert not set_thread_fifo(2**22 + 12345, 1)  # above Linux's default pid_max: no such thread


@pytest.mark.parametrize("name, zenoh", [
    ("rx-0", True), ("tx-0", True), ("acc-1", True), ("net-0", True), ("app-0", True),
    ("jamesd", False), ("python", False), ("rx-", False), ("prx-0", False), ("tx-0x", False),
])
def test_zenoh_runtime_thread_names(name: str, zenoh: bool) -> None:
    assert bool(ZENOH_RUNTIME_THREAD.fullmatch(name)) is zenoh


def test_set_realtime_puts_zenohs_runtime_threads_on_sched_fifo() -> None:
    """Every Zenoh runtime thread ends on SCHED_FIFO 1 — also the receive and transmit threads of a connection that
    came after set_realtime — and no other thread of this process changes policy but the callbacks' own."""
    ep = endpoint(free_port())
    io = ZenohIO(ZenohConfig(listen=(ep,), prefix="rtz/arm"))
    others_before = {tid: os.sched_getscheduler(tid) for tid in process_threads()
                     if tid not in _zenoh_threads()}
    try:
        io.set_realtime(1)
        with ArmClient((ep,), prefix="rtz/arm") as cl:
            assert cl.wait_connected(5.0)
            cl.send_target((0.2, -0.2, -0.1))
            end = time.monotonic() + 5.0
            while io.target.accepted < 1 and time.monotonic() < end:
                time.sleep(0.01)
            assert io.target.accepted == 1
            zt = _zenoh_threads()
            names = {n.split("-")[0] for n in zt.values()}
            assert {"rx", "tx"} <= names, zt  # Zenoh still names its threads this way (else the RT setup misses them)
            if io._threads.refused:
                pytest.skip("SCHED_FIFO not permitted here")
            policies = {zt[tid]: (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) for tid in zt}
            assert all(p == (os.SCHED_FIFO, 1) for p in policies.values()), policies
            for tid, pol in others_before.items():
                if tid in io._threads.elevated:  # a callback's thread (it ran one: test_target_flood checks those)
                    continue
                with contextlib.suppress(OSError):  # (a thread that ended meanwhile)
                    assert os.sched_getscheduler(tid) == pol, process_threads().get(tid)
    finally:
        io.close()
        for tid in set(io._threads.elevated) | set(_zenoh_threads()):  # Zenoh's runtime outlives the session
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
