"""The controller warm-up before the loop (jamesd/control/warmup.py): a throwaway controller through every phase."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from jamesd.compose import build_controller, load_weights
from jamesd.config import Config
from jamesd.control.controller import Controller, Result, TickInput
from jamesd.control.warmup import warm_up


@pytest.mark.parametrize("kind", ["cartesian", "ik", "joint"])
def test_warm_up_runs_every_phase_on_a_throwaway_controller(kind: str) -> None:
    cfg = Config()
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, kind=kind))
    net = load_weights(cfg)
    made: list[Controller] = []
    results: list[Result] = []

    def make() -> Controller:
        ctl = build_controller(cfg, net, 0.02, timed=False)
        update = ctl.update

        def recording(inp: TickInput):  # type: ignore[no-untyped-def]
            out = update(inp)
            results.append(out.result)
            return out

        ctl.update = recording  # type: ignore[method-assign]
        made.append(ctl)
        return ctl

    used = build_controller(cfg, net, 0.02, timed=False)  # the loop's controller
    ticks = warm_up(make, 0.01)
    assert len(made) == 1 and made[0] is not used and ticks == len(results) > 50
    assert {Result.HOLDING, Result.FAULT} <= set(results)
    assert {Result.OK, Result.LIMITED} & set(results)  # it followed a target
    assert made[0].reach is not None and made[0].reach.evaluations > 0
    # the loop's controller is as built: never stepped, no reachability work
    assert used.reach is not None and used.reach.evaluations == 0
    assert np.all(used.safety.result.qdot == 0.0) and used.safety.n_calls == 0
