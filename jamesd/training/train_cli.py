"""``jamesd-train``: train the receding-horizon planner offline (Extended Ritz Method) and export a weights file.

Example (the shipped files)::

    jamesd-train --preset paper --samples 1e7 --seed 1 --out weights/paper_rh.npz --checkpoint /tmp/paper.ckpt.npz
    jamesd-train --preset reach --set U=1.0 --set V=1,10,1,10,1,10 --samples 1e6 --out /tmp/try.npz --no-certify

Any preset field can be overridden with ``--set FIELD=VALUE`` (vectors comma-separated) or a TOML file
(``--config``: top-level keys are preset fields, a ``[train]`` table holds training options); the command line
wins over the file. A progress bar (samples/s, running cost, ETA) goes to stderr. With ``--checkpoint PATH`` the
run saves its optimiser state periodically and on Ctrl-C, and resumes from PATH when it exists (same preset and
options). The export writes ``OUT`` (.npz) and ``OUT`` with suffix ``.json`` (the same record, readable), with the
certificate against the exact solver unless ``--no-certify``. ``--snapshot`` exports the current state of a
checkpoint (same command line plus ``--snapshot``) while its run goes on or after it was interrupted.

The last line (stderr) is the verdict: PASS or FAIL of the certificate against the acceptance limits of the
preset (``jamesd.planner.network.ACCEPTANCE_LIMITS``, weights/README.md), which ``jamesd`` applies at start-up
(it refuses a FAIL or a file without certificate unless ``--allow-uncertified-weights``), and what to do on FAIL.
The JSON summary on stdout carries it as ``verdict``. ``--certify WEIGHTS --out OUT`` certifies an existing file
(e.g. one trained with ``--no-certify``) without training. The exit status does not depend on the verdict.
"""

from __future__ import annotations

import os

# One BLAS thread per training process: the chain's products are tiny and workers already use the cores.
# (Effective only when numpy is first imported below, as it is for the console script.)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

from jamesd.planner import network
from jamesd.planner.problem import NX, PRESETS, Preset, get_preset
from jamesd.training import erim

_VECTOR_FIELDS = ("V", "VN")
_INT_FIELDS = ("N", "nu")
_FLOAT_FIELDS = ("alpha", "beta", "dt", "U", "pos_range", "vel_range")
_PRESET_FIELDS = ("name", *_VECTOR_FIELDS, *_INT_FIELDS, *_FLOAT_FIELDS)
_TRAIN_FIELDS = tuple(f.name for f in dataclasses.fields(erim.TrainConfig))


class UsageError(ValueError):
    """A command-line or config-file value is invalid; the message names it."""


def _as_int(key: str, value: Any) -> int:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{key}: expected an integer, got {value!r}") from None
    if not math.isfinite(f) or f != int(f):
        raise UsageError(f"{key}: expected an integer, got {value!r}")
    return int(f)


def _as_float(key: str, value: Any) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{key}: expected a number, got {value!r}") from None
    if not math.isfinite(f):
        raise UsageError(f"{key}: expected a finite number, got {value!r}")
    return f


def coerce_preset_field(key: str, value: Any) -> Any:
    """A preset field's value from a string (``--set``) or a TOML value, checked for type and range."""
    if key not in _PRESET_FIELDS:
        raise UsageError(f"unknown preset field {key!r} (known: {', '.join(_PRESET_FIELDS)})")
    if key == "name":
        return str(value)
    if key in _VECTOR_FIELDS:
        items = value.split(",") if isinstance(value, str) else list(value) if isinstance(value, list) else None
        if items is None:
            raise UsageError(f"{key}: expected {NX} comma-separated numbers, got {value!r}")
        vec = tuple(_as_float(key, v) for v in items)
        if len(vec) != NX:
            raise UsageError(f"{key}: expected {NX} values (order dx, dvx, dy, dvy, dz, dvz), got {len(vec)}")
        if any(v < 0 for v in vec):
            raise UsageError(f"{key}: weights must be >= 0")
        return vec
    if key in _INT_FIELDS:
        n = _as_int(key, value)
        if n < 1:
            raise UsageError(f"{key}: must be >= 1, got {n}")
        return n
    f = _as_float(key, value)
    if f <= 0:
        raise UsageError(f"{key}: must be > 0, got {f}")
    return f


def coerce_train_field(key: str, value: Any) -> Any:
    """A training option's value (TOML ``[train]`` table), by the type of its default."""
    if key not in _TRAIN_FIELDS:
        raise UsageError(f"unknown training option {key!r} (known: {', '.join(_TRAIN_FIELDS)})")
    default = getattr(erim.TrainConfig(), key)
    if isinstance(default, str):
        return str(value)
    if isinstance(default, int):
        return _as_int(f"train.{key}", value)
    return _as_float(f"train.{key}", value)


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["alpha=0.02", "V=1,10,1,10,5,10"]`` -> coerced preset overrides."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"--set expects FIELD=VALUE, got {item!r}")
        out[key.strip()] = coerce_preset_field(key.strip(), value.strip())
    return out


def read_config(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """A TOML file -> (preset overrides, training options)."""
    try:
        table = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise UsageError(f"--config {path}: {e}") from None
    train_table = table.pop("train", {})
    if not isinstance(train_table, dict):
        raise UsageError(f"--config {path}: [train] must be a table")
    preset = {k: coerce_preset_field(k, v) for k, v in table.items()}
    train = {k: coerce_train_field(k, v) for k, v in train_table.items()}
    return preset, train


def build_parser() -> argparse.ArgumentParser:
    """The jamesd-train argument parser."""
    d = erim.TrainConfig()
    ap = argparse.ArgumentParser(prog="jamesd-train", description=__doc__.split("\n\n")[0].replace("``", ""),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper",
                    help=f"problem preset ({', '.join(sorted(PRESETS))}; joint-reach: the joint-space planner)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help=f"override a preset field ({', '.join(_PRESET_FIELDS)}); vectors comma-separated")
    ap.add_argument("--config", type=Path, help="TOML file: preset fields at top level, [train] options")
    ap.add_argument("--samples", type=float, help=f"random initial states in total (default {d.samples:g})")
    ap.add_argument("--seed", type=int, help=f"seed of the initialisation and the samples (default {d.seed})")
    ap.add_argument("--batch", type=int, help=f"mini-batch per worker step (default {d.batch})")
    ap.add_argument("--optimizer", choices=("adam", "sgd"), help=f"default {d.optimizer}")
    ap.add_argument("--lr", type=float, help=f"initial step size (default {d.lr:g})")
    ap.add_argument("--lr-final", type=float, help=f"final step size, exponential decay (default {d.lr_final:g})")
    ap.add_argument("--momentum", type=float, help=f"eta of eq. (5) for sgd (default {d.momentum:g})")
    ap.add_argument("--near-fraction", type=float,
                    help=f"fraction of each batch sampled near the target, weighted (default {d.near_fraction:g})")
    ap.add_argument("--near-scale", type=float, help=f"smallest near-target scale (default {d.near_scale:g})")
    ap.add_argument("--rh-fraction", type=float,
                    help=f"fraction of each batch from the current RH closed loop (default {d.rh_fraction:g})")
    ap.add_argument("--cost-weighting", choices=("absolute", "relative"),
                    help=f"minimise the expected cost or the expected relative cost J/J_current (default "
                         f"{d.cost_weighting})")
    ap.add_argument("--sampling", choices=("uniform", "sobol"),
                    help=f"initial states of a batch: independent uniform draws or one scrambled Sobol' set "
                         f"(same distribution, lower gradient variance; power-of-two batch) (default {d.sampling})")
    ap.add_argument("--freeze-stages", type=int, metavar="K",
                    help=f"hold the first K stage networks fixed (1 keeps mu_0, the RH law, as it is) "
                         f"(default {d.freeze_stages})")
    ap.add_argument("--precision", choices=("float64", "float32"), help=f"chain arithmetic (default {d.precision})")
    ap.add_argument("--workers", type=int, help=f"training processes (default {d.workers})")
    ap.add_argument("--sync-every", type=int, help=f"steps between parameter averagings (default {d.sync_every})")
    ap.add_argument("--checkpoint", type=Path, help="checkpoint file: resumed if it exists, saved periodically")
    ap.add_argument("--checkpoint-every", type=float, help=f"seconds between saves (default {d.checkpoint_every_s:g})")
    ap.add_argument("--out", type=Path, required=True, help="weights file to write (.npz)")
    ap.add_argument("--init", type=Path, metavar="WEIGHTS",
                    help="continue training from a weights file of the same preset shape (fresh optimiser)")
    ap.add_argument("--snapshot", action="store_true",
                    help="export the current state of --checkpoint (a run in progress or interrupted), no training")
    ap.add_argument("--no-certify", action="store_true", help="skip the certificate against the exact solver")
    ap.add_argument("--certify", type=Path, metavar="WEIGHTS",
                    help="no training: certify an existing weights file and write it with its certificate to --out "
                         "(may be the same file)")
    ap.add_argument("--cert-fh", type=int, default=500, help="held-out states of the FH certificate (default 500)")
    ap.add_argument("--cert-rh", type=int, default=100, help="held-out states of the RH certificate (default 100)")
    ap.add_argument("--cert-steps", type=int, default=150, help="closed-loop steps of the RH certificate")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def configure(args: argparse.Namespace) -> tuple[Preset, erim.TrainConfig]:
    """The preset and the training configuration from parsed arguments (file < command line)."""
    try:
        preset = get_preset(args.preset)
    except KeyError as e:
        raise UsageError(str(e.args[0])) from None
    preset_changes: dict[str, Any] = {}
    train: dict[str, Any] = {}
    if args.config is not None:
        preset_changes, train = read_config(args.config)
    preset_changes.update(parse_set(args.set))
    cli = {"samples": args.samples, "seed": args.seed, "batch": args.batch, "optimizer": args.optimizer,
           "lr": args.lr, "lr_final": args.lr_final, "momentum": args.momentum, "workers": args.workers,
           "precision": args.precision, "near_fraction": args.near_fraction, "near_scale": args.near_scale,
           "rh_fraction": args.rh_fraction, "sync_every": args.sync_every, "checkpoint_every_s": args.checkpoint_every,
           "cost_weighting": args.cost_weighting, "sampling": args.sampling, "freeze_stages": args.freeze_stages}
    for key, value in cli.items():
        if value is not None:
            train[key] = coerce_train_field(key, value)
    try:
        cfg = erim.TrainConfig(**train)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return preset.replace(**preset_changes), cfg


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``jamesd-train``; returns the exit code (0 done, 2 usage error, 130 interrupted)."""
    from jamesd.training import joint_problem, joint_train  # the joint-space presets (Remark 4) have their own CLI

    args_list = sys.argv[1:] if argv is None else argv
    named = [args_list[i + 1] for i, a in enumerate(args_list[:-1]) if a == "--preset"]
    named += [a.partition("=")[2] for a in args_list if a.startswith("--preset=")]
    if named and named[-1] in joint_problem.JOINT_PRESETS:
        return joint_train.main(args_list)
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        preset, cfg = configure(args)
    except UsageError as e:
        ap.error(str(e))
    if args.out.suffix != ".npz":
        ap.error(f"--out must end in .npz, got {args.out}")
    log = sys.stderr
    if args.certify is not None:
        return certify_file(args, ap, log)
    log.write(f"jamesd-train: preset {preset.name} (N={preset.N}, nu={preset.nu}, dt={preset.dt:g} s, "
              f"U={preset.U:g} m/s^2), {cfg.samples:.3g} samples, batch {cfg.batch}, {cfg.optimizer}, "
              f"{cfg.workers} worker(s)\n")
    if args.snapshot and args.checkpoint is None:
        ap.error("--snapshot needs --checkpoint")
    init, extra = None, {}
    if args.init is not None:
        try:
            start = network.load(args.init)
        except network.WeightsError as e:
            ap.error(f"--init: {e}")
        if (start.N, start.nu) != (preset.N, preset.nu):
            ap.error(f"--init {args.init}: N={start.N}, nu={start.nu} but the preset has N={preset.N}, nu={preset.nu}")
        init = erim.pack(start)
        extra["init"] = {"file": str(args.init), "samples": int(start.meta.get("samples", 0)), "meta": start.meta}
    try:
        if args.snapshot:
            result = erim.snapshot(preset, cfg, args.checkpoint, init)
        else:
            result = erim.train(preset, cfg, checkpoint=args.checkpoint, progress=None if args.quiet else log,
                                init=init)
    except ValueError as e:  # a checkpoint from another configuration
        log.write(f"jamesd-train: error: {e}\n")
        return 2
    if not result.completed and not args.snapshot:
        where = f"; resume with the same command (checkpoint {args.checkpoint})" if args.checkpoint else ""
        log.write(f"jamesd-train: interrupted after {result.samples:.3g} samples{where}\n")
        return 130
    net = erim.export(result, preset, cfg, args.out, certify=not args.no_certify,
                      certify_kwargs={"n_fh": args.cert_fh, "n_rh": args.cert_rh, "rh_steps": args.cert_steps},
                      log=log, extra_meta={"command": " ".join(["jamesd-train", *(sys.argv[1:] if argv is None
                                                                                    else argv)]), **extra})
    if init is not None:  # the network has seen the samples of its starting point too
        net.meta["samples_this_run"] = net.meta["samples"]
        net.meta["samples"] = net.meta["samples"] + extra["init"]["samples"]
        network.save(net, args.out)
    args.out.with_suffix(".json").write_text(json.dumps(net.meta, indent=2, sort_keys=True) + "\n")
    summary = {"out": str(args.out), "samples": result.samples, "seconds": round(result.seconds, 1),
               "samples_per_s": round(result.samples / max(result.seconds, 1e-9)),
               "heldout_cost": net.meta["final_cost"]["heldout_mean"]}
    finish(net, args.out, summary, log)
    return 0


def finish(net: network.Network, out: Path, summary: dict[str, Any], log: Any) -> None:
    """Print the JSON summary (stdout), then the verdict line (stderr): the certificate against its preset's
    acceptance limits (weights/README.md), and what to do when it fails."""
    cert = net.meta.get("certificate")
    if cert:
        summary["fh_gap_mean_pct"] = 100 * cert["fh"]["mean_rel_gap"]
        summary["rh_gap_mean_pct"] = 100 * cert["rh"]["mean_rel_gap"]
        summary["rh_gap_p95_pct"] = 100 * cert["rh"]["p95_rel_gap"]
    verdict = network.certificate_verdict(net)
    summary["verdict"] = "PASS" if verdict.passed else "FAIL"
    print(json.dumps(summary), flush=True)
    line = f"jamesd-train: {verdict.summary()}"
    if not verdict.passed:
        line += (f"\njamesd-train: jamesd will refuse {out} (exit 1) unless --allow-uncertified-weights is given; "
                 f"{verdict.advice(str(out))}")
    log.write(line + "\n")
    log.flush()


def certify_file(args: argparse.Namespace, ap: argparse.ArgumentParser, log: Any) -> int:
    """``--certify WEIGHTS``: certify an existing file against the exact solver and write it to ``--out``."""
    from jamesd.training import exact

    try:
        net = network.load(args.certify)
    except network.WeightsError as e:
        ap.error(f"--certify: {e}")
    saved = net.meta.get("preset")
    try:  # the preset as trained (it may carry fields the arrays do not: ``extra``)
        preset = Preset(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})
        if (preset.N, preset.nu) != (net.N, net.nu):
            raise ValueError
    except (AttributeError, TypeError, ValueError):
        preset = net.preset()
    log.write(f"jamesd-train: certifying {args.certify} (preset {preset.name}) against the exact solver...\n")
    log.flush()
    cert = dict(exact.certify(net.mu, preset, n_fh=args.cert_fh, n_rh=args.cert_rh, rh_steps=args.cert_steps))
    net.meta["certificate"] = cert
    network.save(net, args.out)
    args.out.with_suffix(".json").write_text(json.dumps(net.meta, indent=2, sort_keys=True) + "\n")
    finish(net, args.out, {"out": str(args.out), "certified": str(args.certify)}, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
