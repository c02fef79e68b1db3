"""Two state fields of issue 17 through the whole ``jamesd --virtual`` path on simulated time (jamesd.sim):
``beyond_rating`` in every state message when the configuration runs beyond the arm's rating, and
``commands_rejected`` counting malformed operator commands, which change nothing."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np

from jamesd.config import Config
from jamesd.control.kinematics import ArmKinematics
from jamesd.sim import Simulation
from jamesd_client.messages import decode_state
from tests.sim_helpers import config

CFG = Config()
TARGET = ArmKinematics(CFG.robot).fk(np.radians([40.0, 10.0, -10.0, 45.0]))


def _beyond(cfg: Config) -> Config:
    return dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, qd_limit_deg_s=40.0, qd_max_deg_s=40.0,
                                                               allow_beyond_rating=True))


def test_every_state_says_beyond_rating_when_the_configuration_exceeds_it() -> None:
    with Simulation(_beyond(config())) as sim:
        sim.target(TARGET, seq=1)
        sim.run(2.0)
        states = sim.states()
    assert states and all(st["beyond_rating"] is True for st in states)
    assert all(decode_state(p)["beyond_rating"] is True for p in sim.link.state.published)  # as published


def test_within_the_rating_no_state_says_beyond_rating() -> None:
    # allow_beyond_rating alone (no speed above the rating) is not beyond it
    cfg = config()
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, allow_beyond_rating=True))
    with Simulation(cfg) as sim:
        sim.run(0.5)
        states = sim.states()
    assert states and all(st["beyond_rating"] is False for st in states)


BAD_COMMANDS = [b"\xc1 not msgpack", msgpack.packb({"cmd": "explode"}), msgpack.packb({"cmd": 3}),
                msgpack.packb(["hold"]), msgpack.packb({"cmd": "hold", "extra": 1}), b""]


def test_malformed_commands_are_counted_and_change_nothing() -> None:
    with Simulation(config()) as sim:
        sim.target(TARGET, seq=1)
        sim.run(0.5)
        assert sim.state["commands_rejected"] == 0
        for b in BAD_COMMANDS:
            sim.link.put_command(b)
            sim.run(0.05)
        st = sim.state
        assert st["commands_rejected"] == len(BAD_COMMANDS)
        assert st["mode"] == "active" and not st["held"]  # not held, not stopped, still following
        sim.run(6.0)
        st = sim.state
        assert st["target_seq"] == 1 and st["err"] < 0.01
        sim.command("hold")  # a valid command after them is obeyed and not counted
        sim.run(0.1)
        assert sim.state["held"] and sim.state["commands_rejected"] == len(BAD_COMMANDS)
        decode_state(sim.link.state.published[-1])  # the schema accepts the new fields' types
