"""Noise schedules: explicit values, invariants, PyTree behaviour and errors."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdstraj_jax.diffusion import (
    BETA_SCHEDULES,
    Schedule,
    make_schedule,
    register_beta_schedule,
    schedule_from_betas,
)

KINDS = ("linear", "cosine", "quadratic", "sigmoid")

# (betas[0], betas[50], betas[99]), (alpha_bars[0], alpha_bars[50], alpha_bars[99]) for the
# default 100 steps, worked out in float64 from the defining formulas (see schedules.py).
EXPECTED = {
    "linear": (
        (1.0e-4, 0.025302020202020204, 0.05),
        (0.9999, 0.5203048891733488, 0.07823431562186839),
    ),
    "quadratic": (
        (1.0e-4, 0.013896218048132737, 0.05),
        (0.9999, 0.7702303709728144, 0.16873732194307067),
    ),
    "sigmoid": (
        (0.00022338389551607526, 0.025805829267523405, 0.049876616104483934),
        (0.9997766161044839, 0.7279599767667057, 0.07738946113626022),
    ),
    "cosine": (
        (0.0006312815983416931, 0.03154633936072593, 0.999),
        (0.9993687184016583, 0.47826463294547805, 2.4285722793500615e-07),
    ),
}


@pytest.mark.parametrize("kind", KINDS)
def test_explicit_values(kind):
    s = make_schedule(kind)
    assert s.num_steps == 100
    betas, abars = EXPECTED[kind]
    idx = np.array([0, 50, 99])
    np.testing.assert_allclose(np.asarray(s.betas)[idx], betas, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.alpha_bars)[idx], abars, rtol=1e-5)


def test_linear_is_mid_led_default():
    s = make_schedule()
    np.testing.assert_allclose(np.asarray(s.betas), np.linspace(1e-4, 5e-2, 100), rtol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("num_steps", [1, 10, 100, 1000])
def test_invariants(kind, num_steps):
    s = make_schedule(kind, num_steps)
    chex.assert_shape(
        [getattr(s, f) for f in ("betas", "alphas", "alpha_bars", "posterior_variance")],
        (num_steps,),
    )
    ab = np.asarray(s.alpha_bars, np.float64)
    assert np.all(ab > 0.0) and np.all(ab < 1.0)
    assert np.all(np.diff(ab) < 0.0)  # strictly decreasing
    np.testing.assert_allclose(np.asarray(s.alphas), 1.0 - np.asarray(s.betas), 1e-6, 1e-7)
    np.testing.assert_allclose(np.asarray(s.alpha_bars_prev)[0], 1.0)
    np.testing.assert_allclose(np.asarray(s.alpha_bars_prev)[1:], ab[:-1], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.sqrt_alpha_bars) ** 2, ab, rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(s.sqrt_one_minus_alpha_bars) ** 2, 1 - ab, rtol=1e-5, atol=1e-7
    )
    pv = np.asarray(s.posterior_variance)
    assert pv[0] == 0.0 and np.all(pv[1:] > 0.0)
    assert np.all(np.isfinite(np.asarray(s.posterior_log_variance_clipped)))


def test_posterior_coefficients_formula():
    s = make_schedule("linear", 50)
    b = np.linspace(1e-4, 5e-2, 50)
    ab = np.cumprod(1 - b)
    abp = np.concatenate([[1.0], ab[:-1]])
    np.testing.assert_allclose(np.asarray(s.posterior_variance), b * (1 - abp) / (1 - ab), 1e-5)
    np.testing.assert_allclose(
        np.asarray(s.posterior_mean_coef1), b * np.sqrt(abp) / (1 - ab), rtol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(s.posterior_mean_coef2), np.sqrt(1 - b) * (1 - abp) / (1 - ab), rtol=1e-5
    )
    # The two posterior-mean weights sum (times √ᾱ) to √ᾱ_{t-1}: the mean is unbiased.
    np.testing.assert_allclose(
        np.asarray(s.posterior_mean_coef1) + np.asarray(s.posterior_mean_coef2) * np.sqrt(ab),
        np.sqrt(abp),
        rtol=1e-5,
    )


def test_precision_near_t0():
    # 1 − ᾱ_0 = β_0 = 1e-4 must keep float32 relative accuracy (no 1 − 0.9999 cancellation).
    s = make_schedule()
    np.testing.assert_allclose(float(s.sqrt_one_minus_alpha_bars[0]), 1e-2, rtol=1e-6)


def test_custom_betas():
    b = np.array([0.1, 0.2, 0.3])
    for s in (make_schedule(betas=b), make_schedule("custom", betas=b), schedule_from_betas(b)):
        assert s.num_steps == 3
        np.testing.assert_allclose(np.asarray(s.alpha_bars), [0.9, 0.72, 0.504], rtol=1e-6)
    assert make_schedule(betas=b, num_steps=3).num_steps == 3


def test_kwargs_and_dtype():
    s = make_schedule("linear", 10, beta_start=1e-3, beta_end=2e-2, dtype=jnp.float32)
    np.testing.assert_allclose(float(s.betas[-1]), 2e-2, rtol=1e-6)
    assert s.betas.dtype == jnp.float32
    s = make_schedule("cosine", 10, s=0.0, max_beta=0.5)
    assert float(s.betas.max()) <= 0.5


def test_is_pytree_with_static_num_steps():
    s = make_schedule("linear", 8)
    leaves, treedef = jax.tree_util.tree_flatten(s)
    assert len(leaves) == 11 and all(leaf.shape == (8,) for leaf in leaves)
    s2 = jax.tree_util.tree_unflatten(treedef, leaves)
    assert isinstance(s2, Schedule) and s2.num_steps == 8

    @jax.jit
    def f(sched):
        assert isinstance(sched.num_steps, int)  # static under jit
        return sched.alpha_bars[sched.num_steps - 1]

    np.testing.assert_allclose(float(f(s)), float(s.alpha_bars[-1]))
    # vmap over a stack of schedules (a schedule sweep).
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), s, make_schedule("cosine", 8))
    out = jax.vmap(lambda sc: sc.alpha_bars[-1])(stacked)
    chex.assert_shape(out, (2,))


def test_traced_betas_are_differentiable():
    def last_abar(b):
        return schedule_from_betas(b).alpha_bars[-1]

    b = jnp.array([0.1, 0.2, 0.3])
    g = jax.grad(last_abar)(b)
    # d/dβ_i ∏(1 − β_j) = −∏_{j≠i}(1 − β_j)
    np.testing.assert_allclose(np.asarray(g), [-0.56, -0.63, -0.72], rtol=1e-5)
    np.testing.assert_allclose(float(jax.jit(last_abar)(b)), 0.504, rtol=1e-6)


def test_register_beta_schedule():
    name = "constant_test_only"
    register_beta_schedule(name, lambda n, beta=0.1: np.full(n, beta), overwrite=True)
    try:
        s = make_schedule(name, 4, beta=0.5)
        np.testing.assert_allclose(np.asarray(s.alpha_bars), 0.5 ** np.arange(1, 5), rtol=1e-6)
        with pytest.raises((ValueError, TypeError), match="already registered"):
            register_beta_schedule(name, lambda n: np.full(n, 0.1))
    finally:
        BETA_SCHEDULES.pop(name)


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (("nope",), {}, "unknown schedule kind"),
        ((ValueError("a config"),), {}, r"must be a name \(str\), got ValueError$"),
        (("custom",), {}, "needs betas"),
        (("linear", 0), {}, "positive int"),
        (("linear", 2.5), {}, "positive int"),
        (("linear",), {"gamma": 1.0}, "bad parameters"),
        (("cosine",), {"betas": [0.1]}, "kind='custom'"),
        ((), {"betas": [0.1, 1.5]}, r"\(0, 1\]"),
        ((), {"betas": [0.1, 0.0]}, r"\(0, 1\]"),
        ((), {"betas": [[0.1]]}, "1-D"),
        ((), {"betas": [0.1, 0.2], "num_steps": 3}, "num_steps=3"),
    ],
)
def test_errors(args, kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make_schedule(*args, **kwargs)
