"""ERIM trainer: the chain against the problem definition, gradients against finite differences, the optimisers
decrease the cost, parallel training, checkpoints/resume, and the jamesd-train command end to end."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jamesd.planner import network
from jamesd.planner.problem import PAPER, sample_states, step, trajectory_cost
from jamesd.training import erim, train_cli

TINY = PAPER.replace(name="tiny", N=6, nu=5)


def _theta(p=TINY, seed: int = 0) -> np.ndarray:
    return erim.init_params(p.N, p.nu, np.random.default_rng(seed))


def _mean_cost(theta: np.ndarray, p, xi0: np.ndarray) -> float:
    chain = erim.Chain(p, len(xi0))
    chain.forward(theta, xi0)
    return float(chain.cost().mean())


def test_chain_cost_equals_problem_cost_of_its_controls() -> None:
    theta = _theta()
    xi0 = sample_states(np.random.default_rng(1), 9, TINY)
    chain = erim.Chain(TINY, 9)
    chain.forward(theta, xi0)
    J = chain.cost()
    net = erim.to_network(theta, TINY)
    xi, us = xi0.copy(), []
    for i in range(TINY.N):  # the chain is the stage networks applied along the trajectory
        u = net.mu(i, xi)
        np.testing.assert_allclose(chain.X[i], xi, atol=1e-13)
        us.append(u)
        xi = step(xi, u, TINY.dt)
    np.testing.assert_allclose(J, trajectory_cost(xi0, np.stack(us, axis=1), TINY), rtol=1e-12)


def test_init_follows_the_nguyen_widrow_rule() -> None:
    p = PAPER
    K, k, C, b = erim.unpack(_theta(p), p.N, p.nu)
    a_w = (0.7 / 6) * 40 ** (1 / 6)
    a_b = 0.7 * 40 ** (1 / 6)
    assert np.abs(K).max() <= a_w and np.abs(K).max() > 0.95 * a_w
    assert np.abs(k).max() <= a_b and np.abs(k).max() > 0.95 * a_b
    assert np.abs(C).max() <= (0.7 / 40) * 3 ** (1 / 40)
    assert np.abs(b).max() <= 0.7 * 3 ** (1 / 40)


def test_weight_gradient_matches_finite_differences() -> None:
    theta = _theta(seed=2)
    xi0 = sample_states(np.random.default_rng(3), 8, TINY)
    chain = erim.Chain(TINY, 8)
    grad = np.zeros_like(theta)
    chain.loss_grad(theta, xi0, grad)
    # Every parameter of every stage: stage 0's weights act through the whole chain.
    num = np.zeros_like(theta)
    eps = 1e-6
    for j in range(theta.size):
        d = np.zeros_like(theta)
        d[j] = eps
        num[j] = (_mean_cost(theta + d, TINY, xi0) - _mean_cost(theta - d, TINY, xi0)) / (2 * eps)
    assert np.abs(grad).max() > 1e-3
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-7 * np.abs(num).max())


def test_weighted_gradient_matches_finite_differences() -> None:
    theta = _theta(seed=21)
    xi0 = sample_states(np.random.default_rng(22), 6, TINY)
    w = np.array([1.0, 30.0, 0.5, 2.0, 1e3, 1.0])
    grad = np.zeros_like(theta)
    erim.Chain(TINY, 6).loss_grad(theta, xi0, grad, w)

    def wcost(t: np.ndarray) -> float:
        c = erim.Chain(TINY, 6)
        c.forward(t, xi0)
        return float((w * c.cost()).mean())

    d = np.random.default_rng(23).standard_normal(theta.size)
    eps = 1e-6
    assert float(grad @ d) == pytest.approx((wcost(theta + eps * d) - wcost(theta - eps * d)) / (2 * eps), rel=1e-6)


def test_relative_cost_weighting_is_the_gradient_of_the_relative_cost() -> None:
    theta = _theta(seed=24)
    xi0 = sample_states(np.random.default_rng(25), 6, TINY)
    w = np.array([1.0, 3.0, 0.5, 2.0, 10.0, 1.0])
    chain = erim.Chain(TINY, 6)
    chain.forward(theta, xi0)
    J = chain.cost().copy()
    rel = J.mean() / J  # the weights of d/dθ mean_b(J_b(θ) / J_b(θ0)) · mean(J(θ0)) at θ = θ0
    for given in (None, w):
        got, want = np.zeros_like(theta), np.zeros_like(theta)
        chain.loss_grad(theta, xi0, got, given, relative=True)
        erim.Chain(TINY, 6).loss_grad(theta, xi0, want, rel if given is None else given * rel)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="cost_weighting"):
        erim.TrainConfig(cost_weighting="log")


def test_relative_cost_weighting_trains_from_the_command_line() -> None:
    args = train_cli.build_parser().parse_args(["--cost-weighting", "relative", "--samples", "2000", "--out", "x.npz"])
    preset, cfg = train_cli.configure(args)
    assert cfg.cost_weighting == "relative"
    assert "cost_weighting" not in erim._identity(preset, erim.TrainConfig())  # older checkpoints stay resumable
    p = PAPER.replace(name="small", N=10, nu=8)
    run = erim.TrainConfig(samples=20_000, batch=20, lr=3e-3, lr_final=3e-4, workers=1, seed=3,
                           cost_weighting="relative")
    before = erim.heldout_cost(erim.init_params(p.N, p.nu, np.random.default_rng([3, 0])), p, n=500)
    assert erim.heldout_cost(erim.train(p, run).theta, p, n=500) < 0.6 * before


def test_near_target_sampling_scales_and_weights() -> None:
    cfg = erim.TrainConfig(batch=40, near_fraction=0.5, near_scale=0.01)
    xi, w = erim.draw_states(np.random.default_rng(0), 50, cfg, PAPER)
    assert xi.shape == (50, 40, 6) and w.shape == (50, 40)
    scale = np.sqrt(1.0 / w[:, :20])
    assert scale.min() >= 0.01 and scale.max() <= 1.0 and np.all(w[:, 20:] == 1.0)
    assert np.all(np.abs(xi[:, :20]) <= scale[:, :, None] * PAPER.in_scale + 1e-15)
    assert erim.draw_states(np.random.default_rng(0), 5, erim.TrainConfig(batch=40), PAPER)[1] is None


def test_gradient_through_the_full_chain_wrt_initial_state() -> None:
    p = PAPER.replace(name="chain", N=20, nu=7)  # a longer chain
    theta = _theta(p, seed=4)
    xi0 = sample_states(np.random.default_rng(5), 4, p)
    chain = erim.Chain(p, 4)
    chain.loss_grad(theta, xi0, np.zeros_like(theta))
    eps = 1e-6
    for s in range(4):
        for j in range(6):
            a, b = xi0.copy(), xi0.copy()
            a[s, j] += eps
            b[s, j] -= eps
            ca, cb = erim.Chain(p, 4), erim.Chain(p, 4)
            ca.forward(theta, a)
            cb.forward(theta, b)
            num = (ca.cost()[s] - cb.cost()[s]) / (2 * eps)
            assert chain.lam0[s, j] == pytest.approx(num, rel=1e-6, abs=1e-6)


def test_single_precision_chain_matches_the_double_precision_gradient() -> None:
    p = PAPER.replace(name="chain", N=20, nu=10)
    theta = _theta(p, seed=11)
    xi0 = sample_states(np.random.default_rng(12), 16, p)
    g64, g32 = np.zeros_like(theta), np.zeros_like(theta)
    c64, c32 = erim.Chain(p, 16), erim.Chain(p, 16, np.float32)
    c64.loss_grad(theta, xi0, g64)
    c32.loss_grad(theta, xi0, g32)
    assert g32.dtype == np.float64 and c32.X.dtype == np.float32
    np.testing.assert_allclose(g32, g64, rtol=0, atol=1e-5 * np.abs(g64).max())
    np.testing.assert_allclose(c32.cost(), c64.cost(), rtol=1e-5)


def test_random_direction_derivative_of_the_paper_sized_chain() -> None:
    p = PAPER
    theta = _theta(p, seed=6)
    xi0 = sample_states(np.random.default_rng(7), 5, p)
    grad = np.zeros_like(theta)
    erim.Chain(p, 5).loss_grad(theta, xi0, grad)
    d = np.random.default_rng(8).standard_normal(theta.size)
    eps = 1e-6
    num = (_mean_cost(theta + eps * d, p, xi0) - _mean_cost(theta - eps * d, p, xi0)) / (2 * eps)
    assert float(grad @ d) == pytest.approx(num, rel=1e-6)


@pytest.mark.parametrize("optimizer,lr,precision", [("adam", 3e-3, "float64"), ("sgd", 3e-4, "float64"),
                                                    ("adam", 3e-3, "float32")])
def test_training_decreases_the_heldout_cost(optimizer: str, lr: float, precision: str) -> None:
    p = PAPER.replace(name="small", N=10, nu=8)
    cfg = erim.TrainConfig(samples=20_000, batch=20, optimizer=optimizer, lr=lr, lr_final=lr / 10, workers=1,
                           seed=3, precision=precision)
    before = erim.heldout_cost(erim.init_params(p.N, p.nu, np.random.default_rng([3, 0])), p, n=500)
    result = erim.train(p, cfg)
    after = erim.heldout_cost(result.theta, p, n=500)
    assert result.completed and result.samples == 20_000
    assert after < 0.6 * before, (before, after)


# Held-out costs of short seeded runs recorded with the previous, row-major Chain (commit 5154cfa), before the
# chain was re-laid out for speed: the same maths must give the same training run (float64: to rounding).
@pytest.mark.parametrize("precision,rel", [("float64", 1e-9), ("float32", 1e-6)])
def test_short_seeded_run_reproduces_the_previous_chain(precision: str, rel: float) -> None:
    p = PAPER.replace(name="small", N=10, nu=8)
    cfg = erim.TrainConfig(samples=20_000, batch=20, lr=3e-3, lr_final=3e-4, workers=1, seed=3, precision=precision)
    result = erim.train(p, cfg)
    assert erim.heldout_cost(result.theta, p, n=500) == pytest.approx(61.72331386253181, rel=rel)


def test_paper_sized_run_with_weighted_and_rh_samples_reproduces_the_previous_chain() -> None:
    cfg = erim.TrainConfig(samples=4000, batch=50, lr=3e-3, lr_final=1e-3, workers=1, seed=4, near_fraction=0.2,
                           rh_fraction=0.2, rh_horizon=20)
    result = erim.train(PAPER, cfg)
    assert result.running_cost == pytest.approx(746.9996993099089, rel=1e-9)
    assert erim.heldout_cost(result.theta, PAPER, n=500) == pytest.approx(741.9017412866156, rel=1e-9)


def test_a_slow_worker_start_gives_the_same_parameters(monkeypatch: pytest.MonkeyPatch) -> None:
    """The second worker starts from the initial parameters even when its process starts after the first worker
    has run its first block and shared its state (seen under load in CI: a different result, same seed)."""
    p = PAPER.replace(name="small", N=10, nu=8)
    cfg = erim.TrainConfig(samples=2_000, batch=20, lr=3e-3, lr_final=3e-4, workers=2, sync_every=10, seed=3)
    reference = erim.train(p, cfg).theta
    child = erim._child

    def slow_child(*args: object) -> None:
        time.sleep(1.0)  # the first worker's first block (10 steps) ends well before this
        child(*args)

    monkeypatch.setattr(erim, "_child", slow_child)
    np.testing.assert_array_equal(erim.train(p, cfg).theta, reference)


def test_two_workers_average_parameters_and_train() -> None:
    p = PAPER.replace(name="small", N=10, nu=8)
    cfg = erim.TrainConfig(samples=20_000, batch=20, lr=3e-3, lr_final=3e-4, workers=2, sync_every=10, seed=3)
    before = erim.heldout_cost(erim.init_params(p.N, p.nu, np.random.default_rng([3, 0])), p, n=500)
    result = erim.train(p, cfg)
    assert result.completed and result.samples == 20_000 and result.steps == 500
    assert erim.heldout_cost(result.theta, p, n=500) < 0.6 * before
    # Deterministic: the same seed gives the same parameters.
    np.testing.assert_array_equal(erim.train(p, cfg).theta, result.theta)


def test_checkpoint_resume_reproduces_an_uninterrupted_run(tmp_path: Path) -> None:
    p = PAPER.replace(name="small", N=5, nu=4)
    cfg = erim.TrainConfig(samples=4_000, batch=10, workers=1, sync_every=10, lr=3e-3, lr_final=1e-3, seed=9)
    full = erim.train(p, cfg)
    ckpt = tmp_path / "run.ckpt.npz"
    calls = {"n": 0}

    def stop_after_some() -> bool:
        calls["n"] += 1
        return calls["n"] >= 15  # stop at the 15th sync (150 of 400 steps)

    part = erim.train(p, cfg, checkpoint=ckpt, stop=stop_after_some)
    assert not part.completed and part.steps == 150 and ckpt.exists()
    rest = erim.train(p, cfg, checkpoint=ckpt)
    assert rest.completed and rest.steps == 400
    np.testing.assert_allclose(rest.theta, full.theta, rtol=0, atol=1e-12)
    other = erim.TrainConfig(samples=4_000, batch=10, workers=1, sync_every=10, lr=1e-2, lr_final=1e-3, seed=9)
    with pytest.raises(ValueError, match="different preset or training configuration"):
        erim.train(p, other, checkpoint=ckpt)


def test_cli_parses_overrides_and_config_file(tmp_path: Path) -> None:
    cfg_file = tmp_path / "t.toml"
    cfg_file.write_text('alpha = 0.03\nVN = [40, 40, 40, 40, 40, 1]\n[train]\nbatch = 25\noptimizer = "sgd"\n')
    ap = train_cli.build_parser()
    args = ap.parse_args(["--preset", "paper", "--config", str(cfg_file), "--set", "alpha=0.02",
                          "--set", "V=1,10,1,10,5,10", "--set", "N=30", "--samples", "1e5", "--out", "x.npz"])
    preset, cfg = train_cli.configure(args)
    assert preset.alpha == 0.02 and preset.V == (1, 10, 1, 10, 5, 10) and preset.N == 30
    assert preset.VN == (40, 40, 40, 40, 40, 1)
    assert cfg.batch == 25 and cfg.optimizer == "sgd" and cfg.samples == 100_000


@pytest.mark.parametrize("item,msg", [("alpha", "FIELD=VALUE"), ("gamma=1", "unknown preset field"),
                                      ("V=1,2,3", "expected 6 values"), ("N=2.5", "expected an integer"),
                                      ("dt=-0.02", "must be > 0"), ("U=abc", "expected a number")])
def test_cli_rejects_bad_overrides(item: str, msg: str) -> None:
    with pytest.raises(train_cli.UsageError, match=msg):
        train_cli.parse_set([item])


def test_jamesd_train_end_to_end(tmp_path: Path) -> None:
    """The path a user takes: the console script trains, certifies and writes a loadable weights file."""
    out = tmp_path / "tiny.npz"
    cmd = [sys.executable, "-m", "jamesd.training.train_cli", "--preset", "paper", "--set", "N=8", "--set", "nu=6",
           "--samples", "4000", "--batch", "20", "--workers", "2", "--seed", "5", "--lr", "3e-3",
           "--checkpoint", str(tmp_path / "ck.npz"), "--cert-fh", "20", "--cert-rh", "3", "--cert-steps", "10",
           "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "samples/s" in proc.stderr and "ETA" in proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["samples"] == 4000
    net = network.load(out, period_s=0.005)
    assert net.N == 8 and net.nu == 6
    meta = net.meta
    assert meta["samples"] == 4000 and meta["seed"] == 5 and meta["package_version"]
    assert meta["preset"]["N"] == 8 and meta["training_seconds"] > 0
    cert = meta["certificate"]
    assert cert["fh"]["n"] == 20 and cert["rh"]["n"] == 3
    assert json.loads(out.with_suffix(".json").read_text())["samples"] == 4000


def test_jamesd_train_ctrl_c_checkpoint_snapshot_and_resume(tmp_path: Path) -> None:
    ckpt = tmp_path / "ck.npz"
    out = tmp_path / "w.npz"
    cmd = [sys.executable, "-m", "jamesd.training.train_cli", "--preset", "paper", "--set", "N=3", "--set", "nu=3",
           "--samples", "4e4", "--batch", "10", "--workers", "2", "--sync-every", "50", "--checkpoint", str(ckpt),
           "--no-certify", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    proc.stderr.readline()  # the header line
    proc.stderr.readline()  # the first progress line: training is running
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and ckpt.exists() and not out.exists()
    with np.load(ckpt) as z:
        done = int(z["step"])
    assert 0 < done < 2_000
    snap = subprocess.run([*cmd, "--snapshot"], capture_output=True, text=True, timeout=120)
    assert snap.returncode == 0, snap.stderr
    partial = network.load(out)
    assert partial.meta["completed"] is False and partial.meta["samples"] == done * 20
    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    net = network.load(out)
    assert net.meta["samples"] == 40_000 and net.meta["certificate"] is None and net.meta["completed"] is True


def test_jamesd_train_init_continues_from_a_weights_file(tmp_path: Path) -> None:
    first, second = tmp_path / "a.npz", tmp_path / "b.npz"
    base = ["--preset", "paper", "--set", "N=8", "--set", "nu=6", "--batch", "20", "--workers", "1", "--seed", "2",
            "--no-certify", "--quiet"]
    assert train_cli.main([*base, "--samples", "6000", "--lr", "3e-3", "--out", str(first)]) == 0
    assert train_cli.main([*base, "--samples", "4000", "--lr", "3e-4", "--init", str(first), "--out", str(second)]) == 0
    a, b = network.load(first), network.load(second)
    assert b.meta["samples"] == 10_000 and b.meta["samples_this_run"] == 4000 and b.meta["init"]["samples"] == 6000
    assert b.meta["final_cost"]["heldout_mean"] < a.meta["final_cost"]["heldout_mean"]
    with pytest.raises(SystemExit):
        train_cli.main([*base[:-6], "--set", "nu=7", "--samples", "100", "--init", str(first), "--out", str(second)])


def test_rh_states_follow_the_closed_loop_of_mu0() -> None:
    p = PAPER.replace(name="small", N=4, nu=5)
    theta = _theta(p, seed=31)
    net = erim.to_network(theta, p)
    got = erim.rh_states(theta, p, np.random.default_rng(5), 7, 4)
    rng = np.random.default_rng(5)  # the same draws: starts, then the closed-loop lengths
    xi = sample_states(rng, 7, p)
    stop = rng.integers(1, 5, size=7)
    for s in range(7):
        x = xi[s:s + 1]
        for _ in range(stop[s]):
            x = step(x, net.mu(0, x), p.dt)
        np.testing.assert_allclose(got[s], x[0], atol=1e-12)


def test_sobol_sampling_stratifies_every_batch_over_the_box() -> None:
    cfg = erim.TrainConfig(batch=64, sampling="sobol")
    xi, w = erim.draw_states(np.random.default_rng(0), 5, cfg, PAPER)
    assert xi.shape == (5, 64, 6) and w is None
    u = (xi / PAPER.in_scale + 1.0) / 2.0  # back to the unit cube
    assert u.min() >= 0.0 and u.max() < 1.0
    # a scrambled Sobol' set of 2^m points has exactly one point in each of the 2^m strata of every coordinate
    # (independent uniform draws almost never do)
    for b in range(5):
        for j in range(6):
            np.testing.assert_array_equal(np.sort(np.floor(64 * u[b, :, j])), np.arange(64))
    assert not np.array_equal(xi[0], xi[1])  # an independent scrambling per batch
    iid = erim.draw_states(np.random.default_rng(0), 5, erim.TrainConfig(batch=64), PAPER)[0]
    u_iid = (iid / PAPER.in_scale + 1.0) / 2.0
    assert any(len(np.unique(np.floor(64 * u_iid[b, :, j]))) < 64 for b in range(5) for j in range(6))
    with pytest.raises(ValueError, match="power-of-two"):
        erim.TrainConfig(batch=50, sampling="sobol")
    with pytest.raises(ValueError, match="sampling"):
        erim.TrainConfig(sampling="halton")


def test_sobol_batches_estimate_the_same_gradient_with_less_variance() -> None:
    p = PAPER.replace(name="small", N=10, nu=8)
    theta = erim.init_params(p.N, p.nu, np.random.default_rng(3))
    chain = erim.Chain(p, 256)
    grad = np.zeros_like(theta)
    grads = {}
    for sampling in ("uniform", "sobol"):
        xi, _ = erim.draw_states(np.random.default_rng(11), 40, erim.TrainConfig(batch=256, sampling=sampling), p)
        g = np.empty((40, theta.size))
        for j in range(40):
            chain.loss_grad(theta, xi[j], grad)
            g[j] = grad
        grads[sampling] = g
    var_iid = grads["uniform"].var(axis=0, ddof=1).sum()
    var_sobol = grads["sobol"].var(axis=0, ddof=1).sum()
    assert var_sobol < 0.5 * var_iid, (var_sobol, var_iid)
    # the same expected gradient: the two means differ by no more than the iid estimate's own spread
    diff = grads["sobol"].mean(axis=0) - grads["uniform"].mean(axis=0)
    assert float(diff @ diff) < 4.0 * (var_iid + var_sobol) / 40


def test_frozen_stages_stay_fixed_and_the_others_train() -> None:
    p = PAPER.replace(name="small", N=10, nu=8)
    start = erim.train(p, erim.TrainConfig(samples=4000, batch=20, lr=3e-3, lr_final=1e-3, workers=1, seed=3)).theta
    cfg = erim.TrainConfig(samples=8000, batch=32, lr=3e-3, lr_final=1e-3, workers=1, seed=4, freeze_stages=2,
                           sampling="sobol")
    out = erim.train(p, cfg, init=start).theta
    for before, after in zip(erim.unpack(start, p.N, p.nu), erim.unpack(out, p.N, p.nu), strict=True):
        np.testing.assert_array_equal(after[:2], before[:2])  # μ_0 and μ_1 exactly as they were
        assert np.abs(after[2:] - before[2:]).max() > 1e-4
    assert erim.heldout_cost(out, p, n=500) < erim.heldout_cost(start, p, n=500)
    with pytest.raises(ValueError, match="nothing to train"):
        erim.train(p, erim.TrainConfig(samples=100, batch=20, workers=1, freeze_stages=10), init=start)
    with pytest.raises(ValueError, match="freeze_stages"):
        erim.TrainConfig(freeze_stages=-1)


def test_jamesd_train_sobol_and_frozen_stages_from_the_command_line(tmp_path: Path) -> None:
    first, second = tmp_path / "a.npz", tmp_path / "b.npz"
    base = ["--preset", "paper", "--set", "N=8", "--set", "nu=6", "--workers", "1", "--seed", "2", "--no-certify",
            "--quiet"]
    assert train_cli.main([*base, "--batch", "20", "--samples", "6000", "--lr", "3e-3", "--out", str(first)]) == 0
    assert train_cli.main([*base, "--batch", "64", "--samples", "6400", "--lr", "1e-3", "--sampling", "sobol",
                           "--freeze-stages", "1", "--init", str(first), "--out", str(second)]) == 0
    a, b = network.load(first), network.load(second)
    assert b.meta["train"]["sampling"] == "sobol" and b.meta["train"]["freeze_stages"] == 1
    np.testing.assert_array_equal(b.K[0], a.K[0])
    np.testing.assert_array_equal(b.C[0], a.C[0])
    assert b.meta["final_cost"]["heldout_mean"] < a.meta["final_cost"]["heldout_mean"]
    ident = erim._identity(PAPER, erim.TrainConfig())
    assert "sampling" not in ident and "freeze_stages" not in ident  # older checkpoints stay resumable
    assert "sampling" in erim._identity(PAPER, erim.TrainConfig(batch=64, sampling="sobol"))
