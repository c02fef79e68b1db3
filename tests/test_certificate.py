"""Acceptance of planner weights: the certificate's verdict, its limits as documented, jamesd-train's verdict line,
and the daemon refusing weak or uncertified weights at start-up (exit 1) unless overridden."""

from __future__ import annotations

import copy
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jamesd.planner import network
from jamesd.planner.network import ACCEPTANCE_LIMITS, WeightsError, certificate_verdict, require_certified
from jamesd.training import train_cli

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("paper_rh.npz", "reach_rh.npz")


def shipped(name: str = "reach_rh.npz") -> network.Network:
    return network.load(network.WEIGHTS_DIR / name)


def with_certificate(net: network.Network, change) -> network.Network:
    """A copy of ``net`` whose meta's certificate was passed through ``change(cert) -> cert``."""
    out = copy.copy(net)
    out.meta = copy.deepcopy(net.meta)
    out.meta["certificate"] = change(out.meta["certificate"])
    return out


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_weights_pass_their_presets_limits(name: str) -> None:
    v = certificate_verdict(shipped(name))
    assert v.passed, v.summary()
    assert v.limits_of == name.split("_")[0] and len(v.checks) == 5 and not v.problems
    assert v.summary().startswith("PASS")


def test_a_weak_certificate_fails_naming_each_gap_and_its_limit() -> None:
    # the figures of `jamesd-train --preset reach --samples 2e5` (measured: FH 35.2 %, p95 146 %, path 171 mm)
    def weak(c: dict) -> dict:
        c["fh"]["mean_rel_gap"], c["fh"]["p95_rel_gap"] = 0.352, 1.46
        c["rh"]["path_deviation_m"]["p95"] = 0.171
        return c

    v = certificate_verdict(with_certificate(shipped(), weak))
    assert not v.passed
    text = v.summary()
    assert text.startswith("FAIL") and "reach limits" in text
    assert "FH gap mean 35.2 % > 2 %" in text and "FH gap p95 146 % > 10 %" in text
    assert "RH path deviation p95 171 mm > 40 mm" in text
    assert "RH gap mean" not in text  # only the failures are listed
    with pytest.raises(WeightsError, match=r"refused: FAIL.*FH gap mean 35.2 % > 2 %.*--allow-uncertified-weights"):
        require_certified(with_certificate(shipped(), weak), source="w.npz")


@pytest.mark.parametrize("change, problem", [
    (lambda c: None, "no certificate"),
    (lambda c: {}, "no certificate"),
    (lambda c: {**c, "fh": {**c["fh"], "n": 20}}, "certificate too small"),
    (lambda c: {**c, "rh": {**c["rh"], "steps": 10}}, "certificate too small"),
    (lambda c: {**c, "rh": {**c["rh"], "solver": {**c["rh"]["solver"], "unconverged_solves": 3}}},
     "did not converge"),
    (lambda c: {**c, "fh": {**c["fh"], "solver": {**c["fh"]["solver"], "all_converged": False}}},
     "did not converge"),
    (lambda c: {**c, "preset": "paper"}, "certificate is for preset 'paper'"),
])
def test_an_unusable_certificate_fails(change, problem: str) -> None:
    v = certificate_verdict(with_certificate(shipped(), change))
    assert not v.passed and problem in v.summary()


def test_a_missing_or_non_finite_figure_fails() -> None:
    v = certificate_verdict(with_certificate(shipped(), lambda c: {**c, "rh": {**c["rh"], "p95_rel_gap": None}}))
    assert not v.passed and "RH gap p95 missing" in v.summary()
    v = certificate_verdict(with_certificate(shipped(), lambda c: {**c, "fh": {**c["fh"], "mean_rel_gap": 1e400}}))
    assert not v.passed and "FH gap mean inf %" in v.summary()


def test_no_certificate_advises_certifying_and_the_override_returns_the_verdict() -> None:
    bare = with_certificate(shipped(), lambda c: None)
    with pytest.raises(WeightsError, match=r"no certificate.*jamesd-train --certify"):
        require_certified(bare)
    v = require_certified(bare, allow_uncertified=True)
    assert not v.passed


def test_a_preset_without_limits_gets_the_default_ones() -> None:
    net = shipped()
    net.meta = {**net.meta, "preset": {**net.meta["preset"], "name": "mine"}}
    net.meta["certificate"] = {**net.meta["certificate"], "preset": "mine"}
    v = certificate_verdict(net)
    assert v.limits_of == "default" and v.passed and "none stated for preset 'mine'" in v.summary()


def test_the_limits_are_the_ones_weights_readme_documents() -> None:
    text = (ROOT / "weights" / "README.md").read_text()
    section = text.split("## Acceptance limits", 1)[1].split("\n## ", 1)[0]
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| `(\w+)` \|(.*)\|$", section, re.M)}
    assert set(rows) >= set(ACCEPTANCE_LIMITS)
    for name, lim in ACCEPTANCE_LIMITS.items():
        cells = [c.strip() for c in rows[name].split("|")]
        want = [f"{100 * lim.fh_gap_mean:g} %", f"{100 * lim.fh_gap_p95:g} %", f"{100 * lim.rh_gap_mean:g} %",
                f"{100 * lim.rh_gap_p95:g} %", f"{1000 * lim.path_deviation_p95_m:g} mm"]
        assert cells[:5] == want, (name, cells)


# -- what a weights file is -------------------------------------------------------------------------------------

@pytest.mark.parametrize("content, what", [
    (b"K = 1\nk = 2\n", "a text file"),
    (b'{"preset": {"name": "reach"}}', "JSON text"),
    (b"", "empty"),
    (b"\x00\x01\x02garbage", "not a zip archive"),
])
def test_a_file_that_is_not_a_weights_file_says_what_one_is(tmp_path: Path, content: bytes, what: str) -> None:
    path = tmp_path / "w.npz"
    path.write_bytes(content)
    with pytest.raises(WeightsError, match=rf"not a weights file: {what}.*\.npz archive jamesd-train writes") as ei:
        network.load(path)
    assert "pickle" not in str(ei.value)


def test_the_json_record_and_a_npy_array_are_named(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"JSON text \(the record beside a weights file: use reach_rh\.npz\)"):
        network.load(network.WEIGHTS_DIR / "reach_rh.json")
    np.save(tmp_path / "a.npy", np.zeros(3))
    with pytest.raises(WeightsError, match=r"a single numpy array \(\.npy\)"):
        network.load(tmp_path / "a.npy")


# -- jamesd-train's verdict ---------------------------------------------------------------------------------------

TINY = ["--preset", "reach", "--set", "N=8", "--set", "nu=6", "--batch", "20", "--workers", "1", "--seed", "3",
        "--quiet"]


def test_jamesd_train_ends_with_a_fail_verdict_and_what_to_do(tmp_path: Path, capsys) -> None:
    out = tmp_path / "weak.npz"
    assert train_cli.main([*TINY, "--samples", "2000", "--cert-fh", "100", "--cert-rh", "20", "--cert-steps", "100",
                           "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out.strip().splitlines()[-1])["verdict"] == "FAIL"
    last = cap.err.strip().splitlines()
    assert last[-2].startswith("jamesd-train: FAIL: certificate outside the reach limits: FH gap mean")
    assert f"jamesd will refuse {out}" in last[-1] and "--samples 1e7" in last[-1] and f"--init {out}" in last[-1]


def test_jamesd_train_without_certificate_then_certify(tmp_path: Path, capsys) -> None:
    raw, done = tmp_path / "raw.npz", tmp_path / "done.npz"
    assert train_cli.main([*TINY, "--samples", "1000", "--no-certify", "--out", str(raw)]) == 0
    err = capsys.readouterr().err
    assert "FAIL: certificate outside" in err and "no certificate" in err and f"--certify {raw}" in err
    assert train_cli.main(["--certify", str(raw), "--cert-fh", "100", "--cert-rh", "20", "--cert-steps", "100",
                           "--out", str(done)]) == 0
    cap = capsys.readouterr()
    assert "certifying" in cap.err and json.loads(cap.out.strip().splitlines()[-1])["certified"] == str(raw)
    net = network.load(done)
    assert net.meta["certificate"]["fh"]["n"] == 100 and net.meta["samples"] == 1000
    assert json.loads(done.with_suffix(".json").read_text())["certificate"]["rh"]["n"] == 20
    np.testing.assert_array_equal(net.K, network.load(raw).K)
    v = certificate_verdict(net)
    assert not v.problems and cap.err.strip().splitlines()[-2 if not v.passed else -1].startswith(
        f"jamesd-train: {'PASS' if v.passed else 'FAIL'}")


# -- the daemon: refused at start-up (exit 1), started with the override -----------------------------------------

def _weak_file(tmp_path: Path) -> Path:
    def weak(c: dict) -> dict:
        c["fh"]["mean_rel_gap"] = 0.352
        return c

    return network.save(with_certificate(shipped(), weak), tmp_path / "weak.npz")


def _jamesd(*args: str) -> subprocess.CompletedProcess[str]:
    from tests.zenoh_helpers import endpoint, free_port

    cmd = [sys.executable, "-m", "jamesd.cli", "--virtual", "--no-rt", "--max-stall-periods", "1000", "--no-status",
           "--duration", "1",
           "--zenoh-listen", endpoint(free_port()), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_jamesd_refuses_weak_weights_with_exit_1_and_starts_with_the_override(tmp_path: Path) -> None:
    weak = _weak_file(tmp_path)
    r = _jamesd("--weights", str(weak))
    assert r.returncode == 1, r.stderr
    assert "FH gap mean 35.2 % > 2 %" in r.stderr and "--allow-uncertified-weights" in r.stderr
    assert "active" not in r.stderr  # refused before a joint was enabled
    r = _jamesd("--weights", str(weak), "--allow-uncertified-weights")
    assert r.returncode == 0, r.stderr
    assert "running uncertified weights" in r.stderr and "finalized" in r.stderr


def test_the_config_key_is_the_override_too(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[planner]\nweights = "{tmp_path / "bare.npz"}"\nallow_uncertified = true\n')
    network.save(with_certificate(shipped(), lambda c: None), tmp_path / "bare.npz")
    r = _jamesd("--config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert "no certificate" in r.stderr
