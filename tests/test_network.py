"""Weights format: save/load round trip, one test per validation error, forward passes against the definition."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jamesd.planner import network
from jamesd.planner.network import WeightsError
from jamesd.planner.problem import PAPER
from jamesd.training import erim

SMALL = PAPER.replace(name="small", N=4, nu=5)


def make_net(p=SMALL, seed: int = 0) -> network.Network:
    theta = erim.init_params(p.N, p.nu, np.random.default_rng(seed))
    return erim.to_network(theta, p, {"preset": {"name": p.name}, "note": "test"})


def reference_mu(net: network.Network, i: int, xi: np.ndarray) -> np.ndarray:
    """Eq. (4) written out per sample with explicit sums."""
    out = np.zeros(3)
    z = xi / net.in_scale
    for j in range(3):
        acc = net.b[i, j]
        for h in range(net.nu):
            acc += net.C[i, j, h] * np.tanh(sum(net.K[i, h, m] * z[m] for m in range(6)) + net.k[i, h])
        out[j] = net.U * np.tanh(acc)
    return out


def test_round_trip_is_exact_and_pickle_free(tmp_path: Path) -> None:
    net = make_net()
    path = network.save(net, tmp_path / "w.npz")
    with np.load(path, allow_pickle=False) as z:  # the contract: readable without pickles
        assert set(z.files) == {"K", "k", "C", "b", "in_scale", "dt", "U", "alpha", "beta", "N", "V", "VN", "meta"}
        assert z["K"].dtype == np.float64 and z["K"].shape == (4, 5, 6)
        assert z["C"].shape == (4, 3, 5) and z["b"].shape == (4, 3) and z["k"].shape == (4, 5)
        assert int(z["N"]) == 4
        assert json.loads(str(z["meta"]))["note"] == "test"
    back = network.load(path, period_s=0.01)
    for name in ("K", "k", "C", "b", "in_scale", "V", "VN"):
        np.testing.assert_array_equal(getattr(back, name), getattr(net, name))
    assert (back.dt, back.U, back.alpha, back.beta) == (net.dt, net.U, net.alpha, net.beta)
    assert back.preset().V == SMALL.V and back.preset().N == 4


def test_forward_matches_eq4_and_mu0() -> None:
    net = make_net()
    rng = np.random.default_rng(3)
    xi = rng.uniform(-1, 1, (7, 6)) * net.in_scale
    batch = net.mu(2, xi)
    for s in range(7):
        np.testing.assert_allclose(batch[s], reference_mu(net, 2, xi[s]), rtol=1e-12, atol=1e-14)
    mu0 = net.mu0()
    for s in range(7):
        np.testing.assert_allclose(mu0(xi[s]), reference_mu(net, 0, xi[s]), rtol=1e-12, atol=1e-14)
    assert mu0(xi[0]) is mu0(xi[1]) is mu0.u  # its own output buffer, overwritten by each call
    np.testing.assert_allclose(mu0.u, reference_mu(net, 0, xi[1]), rtol=1e-12, atol=1e-14)
    assert np.all(np.abs(batch) <= net.U)


def _write(tmp_path: Path, **changes: object) -> Path:
    net = make_net()
    fields = {"K": net.K, "k": net.k, "C": net.C, "b": net.b, "in_scale": net.in_scale, "dt": net.dt, "U": net.U,
              "alpha": net.alpha, "beta": net.beta, "N": net.N, "V": net.V, "VN": net.VN,
              "meta": np.array(json.dumps(net.meta))}
    for key, value in changes.items():
        if value is None:
            fields.pop(key)
        else:
            fields[key] = value
    path = tmp_path / "bad.npz"
    np.savez(path, **fields)
    return path


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="no such weights file"):
        network.load(tmp_path / "nope.npz")


def test_not_an_npz(tmp_path: Path) -> None:
    path = tmp_path / "junk.npz"
    path.write_bytes(b"this is not a zip file")
    with pytest.raises(WeightsError, match=r"not a weights file: a text file"):
        network.load(path)


def test_pickled_object_array_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path, meta=np.array([{"a": 1}], dtype=object))
    with pytest.raises(WeightsError, match=r"not a readable \.npz"):
        network.load(path)


def test_missing_field(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"missing field.*VN"):
        network.load(_write(tmp_path, VN=None))


def test_wrong_shape_of_k_array(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"K must have shape \[N, nu, 6\]"):
        network.load(_write(tmp_path, K=np.zeros((4, 5, 5))))


def test_inconsistent_shape_of_c_array(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match=r"C must have shape \[4, 3, 5\]"):
        network.load(_write(tmp_path, C=np.zeros((4, 3, 6))))


def test_horizon_disagrees_with_k_array(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="N = 5 but K holds 4"):
        network.load(_write(tmp_path, N=5))


def test_scalar_field_must_be_scalar(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="dt must be a numeric scalar"):
        network.load(_write(tmp_path, dt=np.array([0.02, 0.02])))


def test_non_numeric_array(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="in_scale must be a float array"):
        network.load(_write(tmp_path, in_scale=np.array(["a"] * 6)))


def test_non_finite_weights(tmp_path: Path) -> None:
    K = make_net().K.copy()
    K[1, 2, 3] = np.nan
    with pytest.raises(WeightsError, match="K has 1 non-finite"):
        network.load(_write(tmp_path, K=K))


def test_non_positive_dt(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="dt must be a positive finite number"):
        network.load(_write(tmp_path, dt=0.0))


def test_non_positive_in_scale(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="in_scale must be positive"):
        network.load(_write(tmp_path, in_scale=np.array([0.6, 0.5, 0.6, 0.0, 0.6, 0.5])))


def test_negative_state_weights(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="V and VN must be >= 0"):
        network.load(_write(tmp_path, V=np.array([1, -80, 1, 80, 5, 10.0])))


def test_bad_meta_json(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="meta is not valid JSON"):
        network.load(_write(tmp_path, meta=np.array("{not json")))


def test_meta_must_be_an_object(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="meta must be a JSON object"):
        network.load(_write(tmp_path, meta=np.array("[1, 2]")))


@pytest.mark.parametrize("period", [0.005, 0.01, 0.02, 0.02 / 3])
def test_periods_dividing_dt_are_accepted(tmp_path: Path, period: float) -> None:
    net = network.load(_write(tmp_path), period_s=period)
    assert network.ticks_per_step(net.dt, period) == round(0.02 / period)


@pytest.mark.parametrize("period", [0.015, 0.03, 0.007])
def test_period_not_dividing_dt_is_refused(tmp_path: Path, period: float) -> None:
    with pytest.raises(WeightsError, match="does not divide the planner step dt = 20 ms"):
        network.load(_write(tmp_path), period_s=period)


def test_non_positive_period_is_refused(tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="loop period must be a positive"):
        network.load(_write(tmp_path), period_s=0.0)


@pytest.mark.parametrize("name", ["paper_rh.npz", "reach_rh.npz"])
def test_shipped_weights_load(name: str) -> None:
    path = network.WEIGHTS_DIR / name
    if not path.exists():
        pytest.fail(f"shipped weights file {path} is missing")
    net = network.load(path, period_s=0.01)
    assert net.N >= 1 and net.meta["samples"] >= 1
    assert net.meta.get("certificate"), "shipped weights must carry their certificate"
