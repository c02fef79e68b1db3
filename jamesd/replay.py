"""``jamesd replay DIR``: feed a recording's controller inputs through the controller again and compare.

    jamesd replay runs/today                      # the recorded settings: every tick must match bit for bit
    jamesd replay runs/today --weights other.npz  # where would these weights have commanded differently?
    jamesd replay runs/today --config lab.toml    # ... or this configuration

A recording (``jamesd --record DIR``) holds every :class:`~jamesd.control.controller.TickInput` and the replayable
part of every :class:`~jamesd.control.controller.TickOutput` (``ticks.msgpack``). Replay builds the controller
from the recording's ``config.toml`` (or ``--config``), its weights (or ``--weights``), resets it as the daemon
did at activation, and feeds the recorded inputs in order (open loop: the recorded arm, not a simulated one).
It reports the first tick whose output differs from the recorded one, which field, and by how much, then how many
ticks differ in all. Exit status: 0 every tick matches, 1 one differs, 2 usage or an unreadable recording.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jamesd.compose import build_controller, load_weights
from jamesd.config import Config, ConfigError, load
from jamesd.control.controller import ControlMode, TickInput
from jamesd.daemon import StartupError
from jamesd.io.recorder import CONFIG_FILE, TICKS_FILE, read_ticks, tick_output_record
from jamesd.plant import command_hold_s

EXIT_MATCH, EXIT_DIFFERS, EXIT_USAGE = 0, 1, 2
_ARRAYS = ("qd_cmd", "q_cmd", "x", "x_ref", "xd_ref")
_SCALARS = ("result", "reachable", "saturated", "fault")
_UNITS = {"qd_cmd": "rad/s", "q_cmd": "rad", "x": "m", "x_ref": "m", "xd_ref": "m/s"}


@dataclasses.dataclass
class Difference:
    """The first output that differed: the loop tick, the field, and how much (max |Δ| over its elements)."""

    tick: int
    field: str
    recorded: Any
    replayed: Any
    max_abs: float = math.nan


@dataclasses.dataclass
class ReplayReport:
    """What a replay found."""

    ticks: int = 0
    differing: int = 0
    first: Difference | None = None
    max_abs: dict[str, float] = dataclasses.field(default_factory=dict)


def _same(a: list[float], b: list[float]) -> bool:
    """Bit for bit (NaN equals NaN: "not computed" in both)."""
    return len(a) == len(b) and all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))


def _compare(tick: int, rec: dict[str, Any], got: dict[str, Any], report: ReplayReport) -> bool:
    """True when the replayed output equals the recorded one; records the first difference and the maxima."""
    same = True
    for name in _ARRAYS:
        a, b = rec[name], got[name]
        if _same(a, b):
            continue
        same = False
        d = float(np.nanmax(np.abs(np.subtract(a, b)))) if len(a) == len(b) else math.inf
        d = math.inf if math.isnan(d) else d  # NaN on one side only
        report.max_abs[name] = max(report.max_abs.get(name, 0.0), d)
        if report.first is None:
            report.first = Difference(tick, name, a, b, d)
    for name in _SCALARS:
        if rec.get(name) != got[name]:
            same = False
            if report.first is None:
                report.first = Difference(tick, name, rec.get(name), got[name])
    return same


def replay(directory: str | Path, cfg: Config) -> ReplayReport:
    """Replay ``directory``'s ticks through a controller built from ``cfg``; raises StartupError, OSError,
    ValueError on an unusable recording or configuration."""
    directory = Path(directory)
    if not (directory / TICKS_FILE).is_file():
        raise ValueError(f"{directory / TICKS_FILE}: missing (recordings made before jamesd recorded the "
                         "controller's ticks cannot be replayed)")
    ctl = build_controller(cfg, load_weights(cfg), command_hold_s(cfg), timed=False)
    report = ReplayReport()
    reset = False
    for rec in read_ticks(directory):
        if "reset" in rec:
            ctl.reset(np.asarray(rec["reset"]["q"], dtype=float))
            reset = True
            continue
        if not reset:
            raise ValueError(f"{directory / TICKS_FILE}: ticks before the activation record")
        i = rec["in"]
        target = None if i["target"] is None else np.asarray(i["target"], dtype=float)
        out = ctl.update(TickInput(q=np.asarray(i["q"], dtype=float), qd=np.asarray(i["qd"], dtype=float),
                                   target=target, dt=float(i["dt"]), mode=ControlMode(i["mode"]),
                                   target_time=i.get("target_time")))
        report.ticks += 1
        if not _compare(int(rec["tick"]), rec["out"], tick_output_record(out), report):
            report.differing += 1
    return report


def format_report(report: ReplayReport, period_s: float) -> str:
    """The report in a few lines."""
    if report.ticks == 0:
        return "no ticks recorded"
    if report.first is None:
        return f"{report.ticks} ticks replayed: every output matches the recording bit for bit"
    f = report.first
    if math.isnan(f.max_abs):
        what = f"{f.field}: recorded {f.recorded!r}, replayed {f.replayed!r}"
    else:
        what = (f"{f.field} differs by up to {f.max_abs:.3g} {_UNITS[f.field]} "
                f"(recorded {np.round(f.recorded, 6).tolist()}, replayed {np.round(f.replayed, 6).tolist()})")
    lines = [f"first difference at tick {f.tick} (t = {f.tick * period_s:.2f} s): {what}",
             f"{report.differing} of {report.ticks} ticks differ"]
    if report.max_abs:
        lines.append("largest differences: " + ", ".join(f"{k} {v:.3g} {_UNITS[k]}"
                                                        for k, v in sorted(report.max_abs.items())))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``jamesd replay``."""
    ap = argparse.ArgumentParser(prog="jamesd replay", description=__doc__.splitlines()[0].strip("`"))
    ap.add_argument("dir", metavar="DIR", help="a jamesd --record directory")
    ap.add_argument("--weights", metavar="FILE", help="replay with these planner weights instead of the recorded")
    ap.add_argument("--config", metavar="FILE", help="replay with this configuration instead of DIR/config.toml")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``jamesd replay``; returns the exit status."""
    args = build_parser().parse_args(argv)
    directory = Path(args.dir)
    try:
        cfg = load(args.config or directory / CONFIG_FILE)
        if args.weights:
            cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner,
                                                                       weights=str(Path(args.weights).resolve())))
        report = replay(directory, cfg)
    except (ConfigError, StartupError, OSError, ValueError, KeyError) as exc:
        print(f"jamesd replay: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(format_report(report, cfg.loop.period_ms * 1e-3))
    return EXIT_MATCH if report.first is None else EXIT_DIFFERS
