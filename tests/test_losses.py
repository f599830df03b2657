"""Losses: the bivariate-Gaussian NLL against scipy and by hand, the maneuver mixture with
logsumexp, the true-maneuver NLL, CE, masked MSE, and masking (garbage never leaks)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from cdstraj_jax.training import losses


def scipy_nll(mu, sigma, rho, y):
    sx, sy = sigma
    cov = [[sx**2, rho * sx * sy], [rho * sx * sy, sy**2]]
    return -multivariate_normal(mean=mu, cov=cov).logpdf(y)


def test_bivariate_nll_by_hand():
    # Standard normal at its mean: −log N₂ = log 2π.
    v = losses.bivariate_nll(jnp.zeros(2), jnp.ones(2), jnp.array(0.0), jnp.zeros(2))
    np.testing.assert_allclose(float(v), math.log(2 * math.pi), rtol=1e-6)
    # μ = (1, 2), σ = (2, 0.5), ρ = 0.6, y = (2, 1.5): z = (0.5, −1),
    # quad = (0.25 + 1 + 0.6) / (2 · 0.64) = 1.85 / 1.28.
    expect = (
        math.log(2 * math.pi) + math.log(2) + math.log(0.5) + 0.5 * math.log(0.64) + 1.85 / 1.28
    )
    v = losses.bivariate_nll(
        jnp.array([1.0, 2.0]), jnp.array([2.0, 0.5]), jnp.array(0.6), jnp.array([2.0, 1.5])
    )
    np.testing.assert_allclose(float(v), expect, rtol=1e-6)
    np.testing.assert_allclose(expect, scipy_nll([1, 2], [2, 0.5], 0.6, [2, 1.5]), rtol=1e-10)


def test_the_cs_lstm_test_time_formula_is_not_what_we_compute():
    """CS-LSTM's ``maskedNLLTest`` (copied by STDAN and BAT), with its ``sigX = 1/σx`` and
    ``ohr = (1 − ρ²)^(−1/2)``: ``0.5 ohr² (sigX² dx² + 0.5 sigY² dy² − ρ sigX sigY dx dy)
    − log(sigX sigY ohr) + log 2π`` — the ``0.5`` on the y term and the ``1`` (not 2) on the
    cross term are wrong. It agrees with the exact value only for ρ = 0 and dy = 0."""
    mu, sigma, rho, y = np.array([0.0, 0.0]), np.array([1.5, 0.7]), 0.8, np.array([1.0, -0.5])

    def cslstm(rho, y):
        ohr = 1 / math.sqrt(1 - rho**2)
        sig_x, sig_y = 1 / sigma
        dx, dy = y - mu
        quad = sig_x**2 * dx**2 + 0.5 * sig_y**2 * dy**2 - rho * sig_x * sig_y * dx * dy
        return 0.5 * ohr**2 * quad - math.log(sig_x * sig_y * ohr) + math.log(2 * math.pi)

    def ours(rho, y):
        return float(
            losses.bivariate_nll(
                jnp.asarray(mu, jnp.float32),
                jnp.asarray(sigma, jnp.float32),
                jnp.float32(rho),
                jnp.asarray(y, jnp.float32),
            )
        )

    np.testing.assert_allclose(ours(rho, y), scipy_nll(mu, sigma, rho, y), rtol=1e-5)
    assert abs(cslstm(rho, y) - ours(rho, y)) > 0.1
    np.testing.assert_allclose(
        cslstm(0.0, np.array([1.0, 0.0])), ours(0.0, np.array([1.0, 0.0])), rtol=1e-5
    )


@settings(max_examples=60, deadline=None)
@given(
    mx=st.floats(-50, 50),
    my=st.floats(-50, 50),
    sx=st.floats(0.05, 20),
    sy=st.floats(0.05, 20),
    rho=st.floats(-0.98, 0.98),
    dx=st.floats(-3, 3),
    dy=st.floats(-3, 3),
)
@example(mx=32.50968728216009, my=0.0, sx=0.05078125, sy=1.5, rho=0.875, dx=0.85, dy=0.0)
def test_bivariate_nll_matches_scipy(mx, my, sx, sy, rho, dx, dy):
    # The reference sees the float32-rounded inputs: rounding a 32 m position moves y − μ by
    # up to 2e-6 m, which at σ = 0.05 m is itself a 2e-4 change in the NLL.
    f32 = lambda v: np.asarray(v, np.float32)  # noqa: E731
    mu, sigma = f32([mx, my]), f32([sx, sy])
    rho, y = f32(rho), f32(mu.astype(np.float64) + sigma * np.array([dx, dy]))
    ours = float(losses.bivariate_nll(jnp.asarray(mu), jnp.asarray(sigma), rho, jnp.asarray(y)))
    ref = scipy_nll(
        mu.astype(np.float64), sigma.astype(np.float64), float(rho), y.astype(np.float64)
    )
    np.testing.assert_allclose(ours, ref, rtol=2e-4, atol=2e-4)


def _outputs(rng, b=3, m=6, f=5):
    lat = jax.nn.log_softmax(jnp.asarray(rng.normal(size=(b, 3)), jnp.float32))
    lon = jax.nn.log_softmax(jnp.asarray(rng.normal(size=(b, 2)), jnp.float32))
    mode = (lat[:, :, None] + lon[:, None, :]).reshape(b, 6)
    return SimpleNamespace(
        mode_log_probs=mode if m == 6 else jnp.zeros((b, 1)),
        lat_log_probs=lat if m == 6 else None,
        lon_log_probs=lon if m == 6 else None,
        mu=jnp.asarray(rng.normal(size=(b, m, f, 2)), jnp.float32),
        sigma=jnp.asarray(rng.uniform(0.3, 2.0, size=(b, m, f, 2)), jnp.float32),
        rho=jnp.asarray(rng.uniform(-0.9, 0.9, size=(b, m, f)), jnp.float32),
        nbr_pred=None,
        nbr_pred_mask=None,
        eps_loss=None,
    )


def _np_nll(o, i, m, k, y):
    return scipy_nll(
        np.asarray(o.mu[i, m, k], np.float64),
        np.asarray(o.sigma[i, m, k], np.float64),
        float(o.rho[i, m, k]),
        y,
    )


def test_mixture_nll_is_logsumexp_over_modes_per_valid_point():
    rng = np.random.default_rng(0)
    o = _outputs(rng)
    fut = rng.normal(size=(3, 5, 2)).astype(np.float32)
    mask = np.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]], bool)
    smask = np.array([True, True, True])
    total, count = 0.0, 0
    for i in range(3):
        ks = np.flatnonzero(mask[i])
        if len(ks) == 0:
            continue
        terms = [
            float(o.mode_log_probs[i, m]) - sum(_np_nll(o, i, m, k, fut[i, k]) for k in ks)
            for m in range(6)
        ]
        total += -np.logaddexp.reduce(terms)
        count += len(ks)
    got = float(losses.mixture_nll(o, fut, mask, smask))
    np.testing.assert_allclose(got, total / count, rtol=1e-4)
    # huge errors: logsumexp keeps it finite where a naive log(Σ exp) underflows to −inf
    far = losses.mixture_nll(o, fut + 1e4, mask, smask)
    assert np.isfinite(float(far)) and float(far) > 1e5


def test_marginal_nll_per_step():
    rng = np.random.default_rng(1)
    o = _outputs(rng)
    fut = rng.normal(size=(3, 5, 2)).astype(np.float32)
    mask = np.ones((3, 5), bool)
    mask[0, 4] = False
    got = np.asarray(losses.marginal_nll_per_step(o, fut, mask, np.ones(3, bool)))
    for k in range(5):
        vals = [
            -np.logaddexp.reduce(
                [float(o.mode_log_probs[i, m]) - _np_nll(o, i, m, k, fut[i, k]) for m in range(6)]
            )
            for i in range(3)
            if mask[i, k]
        ]
        np.testing.assert_allclose(got[k], np.mean(vals), rtol=1e-4)


def test_true_mode_nll_mse_and_ce():
    rng = np.random.default_rng(2)
    o = _outputs(rng)
    fut = rng.normal(size=(3, 5, 2)).astype(np.float32)
    mask = np.ones((3, 5), bool)
    mask[1, 3:] = False
    lat, lon = np.array([0, 1, 2]), np.array([1, 0, 1])
    smask = np.array([True, True, False])  # the third sample is padding
    modes = lat * 2 + lon
    nll = [_np_nll(o, i, modes[i], k, fut[i, k]) for i in range(2) for k in range(5) if mask[i, k]]
    got = float(losses.true_mode_nll(o, fut, mask, smask, lat, lon))
    np.testing.assert_allclose(got, np.mean(nll), rtol=1e-5)
    se = [
        np.sum((np.asarray(o.mu[i, modes[i], k]) - fut[i, k]) ** 2)
        for i in range(2)
        for k in range(5)
        if mask[i, k]
    ]
    np.testing.assert_allclose(
        float(losses.true_mode_mse(o, fut, mask, smask, lat, lon)), np.mean(se), rtol=1e-5
    )
    ce = [-float(o.lat_log_probs[i, lat[i]]) - float(o.lon_log_probs[i, lon[i]]) for i in range(2)]
    np.testing.assert_allclose(
        float(losses.maneuver_cross_entropy(o, lat, lon, smask)), np.mean(ce), rtol=1e-5
    )
    # single-mode outputs: mode 0 whatever the maneuver, and no CE
    single = _outputs(rng, m=1)
    assert int(losses.true_mode(single, lat, lon).max()) == 0
    assert float(losses.maneuver_cross_entropy(single, lat, lon, smask)) == 0.0


def test_masked_garbage_never_leaks_into_losses_or_gradients():
    rng = np.random.default_rng(3)
    o = _outputs(rng)
    fut = rng.normal(size=(3, 5, 2)).astype(np.float32)
    mask = np.ones((3, 5), bool)
    mask[0, 2:] = False
    smask = np.array([True, True, False])
    dirty = fut.copy()
    dirty[0, 2:] = np.nan
    dirty[2] = np.inf
    lat, lon = np.array([0, 1, 2]), np.array([1, 0, 1])
    for fn in (
        lambda mu, y: losses.true_mode_nll(
            o.__class__(**{**vars(o), "mu": mu}), y, mask, smask, lat, lon
        ),
        lambda mu, y: losses.mixture_nll(o.__class__(**{**vars(o), "mu": mu}), y, mask, smask),
        lambda mu, y: losses.true_mode_mse(
            o.__class__(**{**vars(o), "mu": mu}), y, mask, smask, lat, lon
        ),
    ):
        clean_v, clean_g = jax.value_and_grad(fn)(o.mu, jnp.asarray(fut))
        dirty_v, dirty_g = jax.value_and_grad(fn)(o.mu, jnp.asarray(dirty))
        np.testing.assert_allclose(float(clean_v), float(dirty_v), rtol=1e-6)
        assert np.all(np.isfinite(np.asarray(dirty_g)))
        np.testing.assert_allclose(np.asarray(clean_g), np.asarray(dirty_g), rtol=1e-6)
    # nothing valid at all: 0, not NaN
    none = np.zeros((3, 5), bool)
    assert float(losses.true_mode_nll(o, fut, none, smask, lat, lon)) == 0.0
    assert float(losses.mixture_nll(o, fut, none, smask)) == 0.0


def test_neighbour_mse_and_total_loss():
    rng = np.random.default_rng(4)
    o = _outputs(rng)
    pred = rng.normal(size=(3, 4, 5, 2)).astype(np.float32)
    pmask = np.array([[1, 1, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]], bool)
    nfut = rng.normal(size=(3, 4, 5, 2)).astype(np.float32)
    nfm = np.ones((3, 4, 5), bool)
    nfm[0, 1, 3:] = False
    nfut[0, 1, 3:] = np.nan
    o.nbr_pred, o.nbr_pred_mask = jnp.asarray(pred), jnp.asarray(pmask)
    smask = np.array([True, True, False])
    valid = nfm & pmask[..., None] & smask[:, None, None]
    se = np.sum((pred - np.nan_to_num(nfut)) ** 2, -1)[valid]
    got = float(losses.neighbour_mse(o, nfut, nfm, smask))
    np.testing.assert_allclose(got, se.mean(), rtol=1e-5)
    np.testing.assert_allclose(
        float(losses.neighbour_mse(o, nfut, nfm, smask, 5.0)), se.mean() / 25, rtol=1e-5
    )
    o.eps_loss = jnp.float32(0.5)
    batch = {
        "fut": rng.normal(size=(3, 5, 2)).astype(np.float32),
        "fut_mask": np.ones((3, 5), bool),
        "lat_maneuver": np.array([0, 1, 2]),
        "lon_maneuver": np.array([0, 1, 0]),
        "sample_mask": smask,
        "nbr_fut": nfut,
        "nbr_fut_mask": nfm,
    }
    terms = losses.loss_terms(o, batch)
    assert set(terms) == {"nll", "nll_mixture", "mse", "maneuver_ce", "eps", "nbr_mse"}
    w = losses.LossWeights(
        nll=1.0, nll_mixture=0.5, mse=0.1, maneuver_ce=2.0, eps=3.0, nbr_mse=0.04
    )
    total, _ = losses.total_loss(o, batch, w)
    expect = (
        terms["nll"]
        + 0.5 * terms["nll_mixture"]
        + 0.1 * terms["mse"]
        + 2 * terms["maneuver_ce"]
        + 3 * 0.5
        + 0.04 * terms["nbr_mse"]
    )
    np.testing.assert_allclose(float(total), float(expect), rtol=1e-6)


@pytest.mark.parametrize("rho", [1.0, -1.0])
def test_degenerate_rho_stays_finite(rho):
    v = losses.bivariate_nll(jnp.zeros(2), jnp.ones(2), jnp.float32(rho), jnp.array([0.1, 0.1]))
    assert np.isfinite(float(v))
