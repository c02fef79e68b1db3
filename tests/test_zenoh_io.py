"""The daemon's Zenoh side on loopback: validation in the subscriber callback (newest valid target, every payload
counted), commands, state."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from jamesd.config import ZenohConfig
from jamesd.io.zenoh import ZenohIO, ZenohSetupError, make_config
from jamesd.messages import StateEncoder, encode_target
from jamesd_client import ArmClient
from tests.zenoh_helpers import endpoint, free_port


@pytest.fixture(scope="module")
def pair():
    ep = endpoint(free_port())
    io = ZenohIO(ZenohConfig(listen=(ep,), prefix="test/arm"))
    cl = ArmClient((ep,), prefix="test/arm")
    assert cl.wait_connected(5.0)
    yield io, cl
    cl.close()
    io.close()


def _poll_until(fn, timeout: float = 2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r = fn()
        if r:
            return r
        time.sleep(0.005)
    return fn()


def test_default_config_is_loopback_peer_without_multicast() -> None:
    cfg = make_config(ZenohConfig())
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_config_file_is_the_base_and_endpoints_are_added(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] }, '
                 'scouting: { multicast: { enabled: false } } }')
    cfg = make_config(ZenohConfig(config_file=str(f), listen=(), connect=("tcp/127.0.0.1:7998",)))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999", "tcp/127.0.0.1:7998"]


def test_bad_endpoint_and_missing_file_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ZenohSetupError, match="invalid Zenoh configuration"):
        make_config(ZenohConfig(listen=("nonsense",)))
    with pytest.raises(ZenohSetupError):
        make_config(ZenohConfig(config_file=str(tmp_path / "missing.json5")))


def test_only_the_newest_target_is_taken(pair) -> None:
    io, cl = pair
    for i in range(20):
        cl.send_target((0.1, 0.0, -0.01 * i), seq=1000 + i)
    time.sleep(0.2)
    assert io.target.poll()
    assert io.target.seq == 1019 and io.target.p[2] == pytest.approx(-0.19)
    assert io.target.newest is io.target.p
    assert not io.target.poll()  # nothing else kept: the newest valid target only
    assert io.target.superseded >= 19 - 1  # (the first may have been taken by an earlier poll)


def test_bad_payloads_are_rejected_counted_and_do_not_replace_the_target(pair) -> None:
    io, cl = pair
    cl.send_target((0.2, 0.1, -0.2), seq=1)
    assert _poll_until(io.target.poll)
    before = io.target.rejected
    bads = [b"garbage", msgpack.packb({"p": [float("nan"), 0, 0]}), msgpack.packb({"p": [0, 0]}),
            msgpack.packb({"p": [9.0, 0, 0]}), msgpack.packb([1, 2, 3])]
    for b in bads:
        cl.send_raw_target(b)
        n = before + bads.index(b) + 1
        _poll_until(lambda n=n: io.target.poll() or io.target.rejected >= n)
    assert io.target.rejected == before + len(bads)
    assert set(io.target.rejected_by) >= {"not_msgpack", "non_finite", "bad_length", "out_of_range", "not_map"}
    assert io.target.rejections() == (io.target.rejected, io.target.rejected_by)
    assert list(io.target.p) == [0.2, 0.1, -0.2] and io.target.valid
    assert list(io.target.newest) == [0.2, 0.1, -0.2]  # what the tick reads is the kept target


def test_commands_arrive_in_order_and_garbage_is_counted(pair) -> None:
    io, cl = pair
    cl.hold()
    cl._cmd_pub.put(b"\x00garbage")
    cl.resume()
    cl.stop()
    time.sleep(0.2)
    got = [io.command.poll() for _ in range(4)]
    assert got == ["hold", "resume", "stop", None]
    assert io.command.rejected == 1


def test_state_published_and_decoded_by_client(pair) -> None:
    io, cl = pair
    enc = StateEncoder(4)
    enc.msg["mode"] = "active"
    time.sleep(0.1)
    for i in range(5):
        enc.msg["tick"] = i
        io.state.publish(enc.pack())
    st = _poll_until(lambda: cl.latest_state(0.05))
    assert st is not None and st["mode"] == "active" and st["tick"] == 4
    assert io.state.published >= 5


def test_a_burst_of_offers_leaves_the_newest_pending(pair) -> None:
    """1000 targets between two polls: every one validated and counted, the newest taken (its speed:
    benchmarks/target_flood.py)."""
    io, _ = pair
    inbox = io.target
    for i in range(1000):
        assert inbox.offer(encode_target((0.1, 0.2, -0.3 + 1e-4 * i), seq=i))
    assert inbox.accepted >= 1000 and inbox.superseded >= 999
    assert inbox.poll() and inbox.seq == 999 and inbox.p[2] == -0.3 + 1e-4 * 999
    assert not inbox.poll()


def test_port_in_use_is_a_clear_error() -> None:
    ep = endpoint(free_port())
    io = ZenohIO(dataclasses.replace(ZenohConfig(), listen=(ep,)))
    try:
        with pytest.raises(ZenohSetupError, match=r"the Zenoh endpoint tcp/127\.0\.0\.1:\d+ is already in use"):
            ZenohIO(dataclasses.replace(ZenohConfig(), listen=(ep,)))
    finally:
        io.close()
    assert isinstance(zenoh.Config(), zenoh.Config)


def test_client_listens_nowhere_by_default() -> None:
    from jamesd_client import client_config

    cfg = client_config(("tcp/127.0.0.1:7447",))
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_empty_listen_means_nowhere_without_a_file() -> None:
    cfg = make_config(ZenohConfig(listen=(), connect=("tcp/127.0.0.1:7000",)))
    assert json.loads(cfg.get_json("listen/endpoints")) == []
