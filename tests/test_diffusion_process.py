"""Forward process, x0 prediction, posterior, the ε/x₀/v parametrizations and their losses."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdstraj_jax.diffusion import (
    PREDICTIONS,
    as_eps,
    denoising_loss,
    eps_from_prediction,
    eps_loss,
    make_schedule,
    posterior,
    predict_x0,
    prediction_target,
    q_sample,
)
from tests.helpers import gaussian_eps, gaussian_oracle

SCHED = make_schedule("linear", 100)


def test_q_sample_statistics():
    # x_t | x_0 ~ N(√ᾱ_t x_0, 1 − ᾱ_t): 200k draws, so the standard error of the mean is
    # ≤ 1/√200000 ≈ 0.0022 and of the variance ≤ √2/√200000 ≈ 0.0032; tolerance 5 s.e.
    n = 200_000
    x0 = jnp.array([2.0, -1.0])
    for t in (0, 50, 99):
        noise = jax.random.normal(jax.random.key(t), (n, 2))
        xt = q_sample(SCHED, jnp.broadcast_to(x0, (n, 2)), jnp.full((n,), t), noise)
        ab = float(SCHED.alpha_bars[t])
        np.testing.assert_allclose(np.asarray(xt.mean(0)), np.sqrt(ab) * x0, atol=0.011)
        np.testing.assert_allclose(np.asarray(xt.var(0)), [1 - ab] * 2, atol=0.016)


def test_q_sample_broadcasting_and_scalar_t():
    x0 = jnp.ones((3, 4, 2))
    noise = jnp.zeros_like(x0)
    t = jnp.array([0, 50, 99])
    out = q_sample(SCHED, x0, t, noise)
    chex.assert_shape(out, (3, 4, 2))
    np.testing.assert_allclose(np.asarray(out[:, 0, 0]), np.asarray(SCHED.sqrt_alpha_bars[t]))
    out_scalar = q_sample(SCHED, x0, 50, noise)
    np.testing.assert_allclose(np.asarray(out_scalar), np.asarray(out[1:2]).repeat(3, 0))


def test_predict_x0_inverts_q_sample():
    k1, k2 = jax.random.split(jax.random.key(0))
    x0 = jax.random.normal(k1, (6, 5, 2))
    noise = jax.random.normal(k2, (6, 5, 2))
    t = jnp.array([0, 1, 10, 50, 98, 99])
    xt = q_sample(SCHED, x0, t, noise)
    chex.assert_trees_all_close(predict_x0(SCHED, xt, t, noise), x0, atol=2e-5, rtol=1e-5)


def test_posterior_matches_gaussian_conditioning():
    # q(x_{t−1} | x_t, x_0) ∝ N(x_t; √α_t x_{t−1}, β_t) N(x_{t−1}; √ᾱ_{t−1} x_0, 1 − ᾱ_{t−1}):
    # precision λ = α_t/β_t + 1/(1 − ᾱ_{t−1}), mean = (√α_t x_t/β_t + √ᾱ_{t−1} x_0/(1−ᾱ_{t−1}))/λ.
    b = np.linspace(1e-4, 5e-2, 100)
    ab = np.cumprod(1 - b)
    x0 = np.array([[0.3, -2.0]] * 3)
    xt = np.array([[1.0, 0.5]] * 3)
    t = np.array([1, 40, 99])
    mean, var, log_var = posterior(SCHED, jnp.asarray(x0), jnp.asarray(xt), jnp.asarray(t))
    abp = ab[t - 1]
    lam = (1 - b[t]) / b[t] + 1 / (1 - abp)
    exp_mean = (
        np.sqrt(1 - b[t])[:, None] * xt / b[t][:, None] + (np.sqrt(abp) / (1 - abp))[:, None] * x0
    ) / lam[:, None]
    np.testing.assert_allclose(np.asarray(mean), exp_mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(var)[:, 0], 1 / lam, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(log_var)[:, 0], np.log(1 / lam), rtol=1e-4)
    chex.assert_shape([var, log_var], (3, 1))


def test_posterior_at_t0_is_x0():
    x0 = jnp.array([[1.0, 2.0]])
    mean, var, log_var = posterior(SCHED, x0, jnp.array([[5.0, -5.0]]), jnp.array([0]))
    chex.assert_trees_all_close(mean, x0, atol=1e-6)
    assert float(var[0, 0]) == 0.0 and np.isfinite(float(log_var[0, 0]))


def test_eps_loss_of_optimal_eps_is_posterior_variance():
    # For Gaussian data the Bayes-optimal ε̂ leaves E_t[Var(ε | x_t)] =
    # E_t[1 − (1 − ᾱ_t)/(ᾱ_t s² + 1 − ᾱ_t)]; 50 keys × 4000 examples × 2 dims ⇒ s.e. ≈ 0.003.
    mu, s = 1.5, 0.5
    ab = np.asarray(SCHED.alpha_bars, np.float64)
    expected = np.mean(1 - (1 - ab) / (ab * s**2 + 1 - ab))
    x0 = mu + s * jax.random.normal(jax.random.key(1), (4000, 2))
    keys = jax.random.split(jax.random.key(2), 50)
    eps_fn = gaussian_eps(SCHED, mu, s)
    losses = jax.jit(jax.vmap(lambda k: eps_loss(eps_fn, SCHED, x0, k)))(keys)
    np.testing.assert_allclose(float(losses.mean()), expected, atol=0.01)


def test_eps_loss_zero_predictor_is_noise_power():
    x0 = jnp.ones((5000, 3))
    loss = eps_loss(lambda x, t, c: jnp.zeros_like(x), SCHED, x0, jax.random.key(0))
    np.testing.assert_allclose(float(loss), 1.0, atol=0.03)


def test_eps_loss_mask_and_context():
    x0 = jnp.ones((4, 3, 2))
    seen = {}

    def eps_fn(x, t, context):
        seen["t"], seen["ctx"] = t, context
        # Perfect on the first two examples' first step, garbage elsewhere.
        return jnp.full_like(x, 100.0)

    key = jax.random.key(3)
    full = jax.jit(lambda k: eps_loss(eps_fn, SCHED, x0, k, context="ctx"))(key)
    assert seen["ctx"] == "ctx"
    chex.assert_shape(seen["t"], (4,))
    assert seen["t"].dtype == jnp.int32
    # The mask selects a subset; its value must equal the mean over that subset only.
    loss_fn = jax.jit(lambda k, m: eps_loss(eps_fn, SCHED, x0, k, mask=m))
    mask = jnp.array([[1, 0, 0], [1, 1, 0], [0, 0, 0], [0, 0, 0]], bool)
    masked = loss_fn(key, mask)
    _, kn = jax.random.split(key)
    noise = jax.random.normal(kn, x0.shape)
    err = (noise - 100.0) ** 2
    np.testing.assert_allclose(float(masked), float(err[np.asarray(mask)].mean()), rtol=1e-5)
    np.testing.assert_allclose(float(full), float(err.mean()), rtol=1e-5)
    # [B]-shaped mask broadcasts over the trailing axes; an all-false mask gives 0.
    per_agent = loss_fn(key, jnp.array([1, 0, 0, 1]))
    np.testing.assert_allclose(float(per_agent), float(err[np.array([0, 3])].mean()), rtol=1e-5)
    assert float(loss_fn(key, jnp.zeros(4))) == 0.0


def test_eps_loss_t_is_uniform():
    ts = []

    def eps_fn(x, t, context):
        ts.append(t)
        return jnp.zeros_like(x)

    eps_loss(eps_fn, SCHED, jnp.zeros((100_000, 1)), jax.random.key(4))
    counts = np.bincount(np.asarray(ts[0]), minlength=100)
    assert counts.shape == (100,) and counts.min() > 800 and counts.max() < 1200  # ~1000 ± 3σ


def test_eps_loss_is_differentiable_and_jittable():
    def loss(w, x0, key):
        return eps_loss(lambda x, t, c: w * x, SCHED, x0, key)

    x0 = jnp.ones((64, 2))
    g = jax.jit(jax.grad(loss))(jnp.float32(0.5), x0, jax.random.key(5))
    assert np.isfinite(float(g))
    # loss(w) = E[(ε − w x_t)²] is quadratic in w: check the gradient against a central difference.
    f = jax.jit(loss)
    fd = (f(0.5 + 1e-2, x0, jax.random.key(5)) - f(0.5 - 1e-2, x0, jax.random.key(5))) / 2e-2
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-3)


@pytest.mark.parametrize("t", [0, 37, 99])
def test_predict_x0_scalar_t(t):
    x = jnp.ones((2, 3))
    out = predict_x0(SCHED, x, jnp.int32(t), jnp.zeros_like(x))
    np.testing.assert_allclose(np.asarray(out), 1 / float(SCHED.sqrt_alpha_bars[t]), rtol=1e-6)


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_eps_from_prediction_inverts_the_target(prediction):
    k1, k2 = jax.random.split(jax.random.key(6))
    x0 = jax.random.normal(k1, (6, 5, 2))
    noise = jax.random.normal(k2, (6, 5, 2))
    t = jnp.array([0, 1, 10, 50, 98, 99])
    xt = q_sample(SCHED, x0, t, noise)
    target = prediction_target(SCHED, x0, t, noise, prediction)
    # x0 → ε divides by √(1 − ᾱ_0) = 0.01 at t = 0, so float32 rounding of x_t grows 100×.
    atol = 2e-3 if prediction == "x0" else 2e-5
    chex.assert_trees_all_close(
        eps_from_prediction(SCHED, xt, t, target, prediction), noise, atol=atol, rtol=1e-4
    )


def test_prediction_targets():
    x0, noise, t = jnp.full((3, 2), 2.0), jnp.full((3, 2), -1.0), jnp.array([0, 50, 99])
    a = np.asarray(SCHED.sqrt_alpha_bars)[np.asarray(t)][:, None]
    s = np.asarray(SCHED.sqrt_one_minus_alpha_bars)[np.asarray(t)][:, None]
    chex.assert_trees_all_close(prediction_target(SCHED, x0, t, noise, "eps"), noise)
    chex.assert_trees_all_close(prediction_target(SCHED, x0, t, noise, "x0"), x0)
    v = prediction_target(SCHED, x0, t, noise, "v")
    np.testing.assert_allclose(np.asarray(v), np.broadcast_to(-a - 2 * s, (3, 2)), rtol=1e-6)
    # v is a rotation of (x_0, ε): ‖v‖² + ‖√ᾱ x_0 + √(1−ᾱ) ε‖² = ‖x_0‖² + ‖ε‖².
    xt = q_sample(SCHED, x0, t, noise)
    np.testing.assert_allclose(np.asarray(v**2 + xt**2), 5.0, rtol=1e-5)


@pytest.mark.parametrize("prediction", PREDICTIONS)
def test_denoising_loss_of_the_optimal_predictor(prediction):
    # With σ_t² = 1 − ᾱ_t and r_t = ᾱ_t s² + σ_t²: Var(ε | x_t) = ᾱ_t s²/r_t,
    # Var(x_0 | x_t) = s² σ_t²/r_t = Var(ε | x_t)/SNR_t and Var(v | x_t) = s²/r_t =
    # Var(ε | x_t)(1 + 1/SNR_t): the minimum of each loss, averaged over the uniform t.
    mu, s = 1.5, 0.5
    ab = np.asarray(SCHED.alpha_bars, np.float64)
    r = ab * s**2 + 1 - ab
    expected = {"eps": ab * s**2 / r, "x0": s**2 * (1 - ab) / r, "v": s**2 / r}[prediction]
    x0 = mu + s * jax.random.normal(jax.random.key(1), (4000, 2))
    keys = jax.random.split(jax.random.key(2), 50)
    fn = gaussian_oracle(SCHED, mu, s, prediction)
    losses = jax.jit(jax.vmap(lambda k: denoising_loss(fn, SCHED, x0, k, prediction=prediction)))(
        keys
    )
    np.testing.assert_allclose(float(losses.mean()), expected.mean(), rtol=0.03)


def test_eps_loss_is_denoising_loss_of_eps():
    x0 = jax.random.normal(jax.random.key(7), (32, 3, 2))
    mask = jnp.arange(32)[:, None] % 3 < jnp.arange(3)[None]
    fn = lambda x, t, c: 0.3 * x  # noqa: E731
    key = jax.random.key(8)
    chex.assert_trees_all_equal(
        eps_loss(fn, SCHED, x0, key, mask=mask),
        denoising_loss(fn, SCHED, x0, key, prediction="eps", mask=mask),
    )
    # Same draws of t and ε, another target: the x₀-loss of the same network differs.
    x0_loss = denoising_loss(fn, SCHED, x0, key, prediction="x0", mask=mask)
    assert abs(float(x0_loss) - float(eps_loss(fn, SCHED, x0, key, mask=mask))) > 1e-3


def test_unknown_prediction_is_refused():
    x0 = jnp.zeros((2, 2))
    with pytest.raises((ValueError, TypeError), match="unknown prediction 'score'"):
        denoising_loss(lambda x, t, c: x, SCHED, x0, jax.random.key(0), prediction="score")
    with pytest.raises((ValueError, TypeError), match="unknown prediction"):
        as_eps(lambda x, t, c: x, SCHED, "x_0")


def test_as_eps_of_eps_is_the_function_itself():
    fn = jax.tree_util.Partial(lambda w, x, t, c: w * x, jnp.float32(2.0))
    assert as_eps(fn, SCHED, "eps") is fn
