"""Reverse diffusion: exactness against closed-form Gaussian chains, DDIM/DDPM equivalence,
timesteps, tracing/compilation behaviour, the prepared (hoisted) path and samplers as values."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdstraj_jax.diffusion import (
    DDIM,
    DDPM,
    PREDICTIONS,
    as_eps,
    clip_denoised,
    inference_timesteps,
    make_schedule,
    sample,
    sampler_from_name,
    standard_normal,
)
from tests.helpers import gaussian_eps, gaussian_oracle

# Per-dimension data distribution x_0 ~ N(MU, S²) for one sample of shape (2, 4).
MU = np.array([[1.5, -1.0, 0.0, 3.0], [0.5, 2.0, -2.5, 0.25]])
S = np.array([[0.5, 1.0, 0.2, 2.0], [0.3, 0.8, 1.5, 0.05]])
K = 4000  # samples: pooled over 8 dims, 32k standardised values ⇒ s.e. ≈ 0.0056 (mean, std)


def exact_chain(betas, timesteps, prev, *, method, eta=0.0, mu=MU, s=S):
    """Mean and std of the sampler's output for Gaussian data, propagated in float64.

    The update with the analytic ε is affine in x_t, x_p = g x_t + h + σ z, so a Gaussian
    stays Gaussian: m ← g m + h, v ← g² v + σ². The update is written here straight from the
    papers (DDPM Alg. 2, respaced; DDIM eq. 12), independently of the library's coefficients.
    """
    b = np.asarray(betas, np.float64)
    ab = np.cumprod(1 - b)
    m, v = np.zeros_like(mu), np.ones_like(mu)
    for t, p in zip(timesteps, prev, strict=True):
        abt, abp = ab[t], (ab[p] if p >= 0 else 1.0)

        def eps(x, abt=abt):
            return (x - np.sqrt(abt) * mu) * np.sqrt(1 - abt) / (abt * s**2 + 1 - abt)

        if method in ("ddpm", "ddpm_beta"):
            alpha = abt / abp
            beta = 1 - alpha

            def f(x, alpha=alpha, beta=beta, abt=abt):
                return (x - beta / np.sqrt(1 - abt) * eps(x)) / np.sqrt(alpha)

            var = beta * (1 - abp) / (1 - abt) if method == "ddpm" else beta
            var = var if p >= 0 else 0.0
        else:
            var = eta**2 * (1 - abp) / (1 - abt) * (1 - abt / abp)

            def f(x, abt=abt, abp=abp, var=var):
                x0 = (x - np.sqrt(1 - abt) * eps(x)) / np.sqrt(abt)
                return np.sqrt(abp) * x0 + np.sqrt(max(1 - abp - var, 0.0)) * eps(x)

        h = f(np.zeros_like(mu))
        g = f(np.ones_like(mu)) - h
        m, v = g * m + h, g * g * v + var
    return m, np.sqrt(v)


def assert_matches(x, mean, std, *, mean_tol=0.025, std_tol=0.02):
    """Pooled standardised statistics: |E z| ≤ mean_tol, |sd z − 1| ≤ std_tol (≈ 4.5 s.e.)."""
    chex.assert_shape(x, (K, *MU.shape))
    z = (np.asarray(x, np.float64) - mean) / std
    assert abs(z.mean()) <= mean_tol, (z.mean(), z.mean(axis=0))
    assert abs(z.std() - 1) <= std_tol, (z.std(), z.std(axis=0))


CASES = [
    # (schedule kind, num_steps, method, num_inference_steps, eta)
    ("linear", 100, "ddpm", None, 0.0),
    ("linear", 100, "ddpm_beta", None, 0.0),
    ("cosine", 100, "ddpm", 20, 0.0),  # respaced ancestral sampling
    ("linear", 100, "ddim", 10, 0.0),
    ("linear", 100, "ddim", 20, 0.0),
    ("cosine", 100, "ddim", 25, 0.5),
    ("cosine", 50, "ddim", None, 1.0),
]


@pytest.mark.parametrize(("kind", "n", "method", "steps", "eta"), CASES)
def test_matches_exact_gaussian_chain(kind, n, method, steps, eta):
    sched = make_schedule(kind, n)
    x = sample(
        gaussian_eps(sched, MU, S),
        sched,
        jax.random.key(0),
        MU.shape,
        num_samples=K,
        sampler=sampler_from_name(method, steps=steps, eta=eta),
    )
    ts, ps = inference_timesteps(n, steps)
    mean, std = exact_chain(sched.betas, ts, ps, method=method, eta=eta)
    assert_matches(x, mean, std)


@pytest.mark.parametrize(("method", "steps"), [("ddpm", None), ("ddim", 200)])
def test_reproduces_known_gaussian(method, steps):
    # With ᾱ_{Γ−1} ≈ 0 and many steps the sampler recovers the data distribution itself:
    # pooled over the 8 dims, |E[(x − μ)/s]| ≤ 0.03 and |sd[(x − μ)/s] − 1| ≤ 0.03 (seeded).
    # (The exact discretisation bias of these configurations is below 0.5% in sd.)
    sched = make_schedule("cosine", 1000)
    x = sample(
        gaussian_eps(sched, MU, S),
        sched,
        jax.random.key(1),
        MU.shape,
        num_samples=K,
        sampler=sampler_from_name(method, steps=steps),
    )
    assert_matches(x, MU, S, mean_tol=0.03, std_tol=0.03)


def test_ddim_eta1_full_equals_ddpm():
    # η = 1 with every step visited is algebraically the DDPM posterior step; both draw the
    # same noise from the same key, so they agree sample by sample, hence in distribution.
    sched = make_schedule("linear", 100)
    eps_fn = gaussian_eps(sched, MU, S)
    kw = dict(num_samples=K, context=None)
    a = sample(eps_fn, sched, jax.random.key(2), MU.shape, sampler=DDPM(), **kw)
    b = sample(eps_fn, sched, jax.random.key(2), MU.shape, sampler=DDIM(None, eta=1.0), **kw)
    b2 = sample(
        eps_fn,
        sched,
        jax.random.key(2),
        MU.shape,
        sampler=DDIM(100, eta=1.0),
        **kw,
    )
    chex.assert_trees_all_close(a, b, b2, atol=1e-4, rtol=1e-4)
    ts, ps = inference_timesteps(100)
    assert_matches(b, *exact_chain(sched.betas, ts, ps, method="ddpm"))


def test_inference_timesteps_explicit():
    t, p = inference_timesteps(100, 10)
    np.testing.assert_array_equal(t, [99, 89, 79, 69, 59, 49, 39, 29, 19, 9])
    np.testing.assert_array_equal(p, [89, 79, 69, 59, 49, 39, 29, 19, 9, -1])
    t, _ = inference_timesteps(100, 10, "leading")
    np.testing.assert_array_equal(t, [90, 80, 70, 60, 50, 40, 30, 20, 10, 0])
    t, _ = inference_timesteps(100, 10, "linspace")
    np.testing.assert_array_equal(t, [99, 88, 77, 66, 55, 44, 33, 22, 11, 0])
    for spacing in ("trailing", "leading", "linspace"):
        t, p = inference_timesteps(100, 100, spacing)
        np.testing.assert_array_equal(t, np.arange(99, -1, -1))
        np.testing.assert_array_equal(p, np.arange(98, -2, -1))
    for n, s in [(100, 30), (100, 99), (7, 3), (1000, 17), (5, 1)]:
        t, p = inference_timesteps(n, s)
        assert len(t) == s and t[0] == n - 1 and np.all(np.diff(t) < 0) and t[-1] >= 0
        assert t.dtype == np.int32 and p[-1] == -1


def test_no_retrace_on_second_call():
    traces = {"eps": 0, "prep": 0}

    def eps_fn(x, t, cache):
        traces["eps"] += 1
        return cache["w"] * x + cache["table"][t]

    def prepare_fn(context):
        traces["prep"] += 1
        return {"w": context, "table": jnp.zeros((10,))}

    sched = make_schedule("linear", 10)
    kw = dict(num_samples=3, prepare_fn=prepare_fn)
    x1 = sample(eps_fn, sched, jax.random.key(0), (2,), context=jnp.float32(0.1), **kw)
    first = dict(traces)
    assert first["eps"] >= 1 and first["prep"] == 1
    # New key, new context values, a different schedule of the same length: no retrace.
    x2 = sample(eps_fn, sched, jax.random.key(1), (2,), context=jnp.float32(0.2), **kw)
    sched2 = make_schedule("cosine", 10)
    sample(eps_fn, sched2, jax.random.key(1), (2,), context=jnp.float32(0.2), **kw)
    assert traces == first
    assert not np.allclose(np.asarray(x1), np.asarray(x2))
    # A traced eta sweeps DDIM without recompiling.
    kw = dict(num_samples=3, prepare_fn=prepare_fn)
    for eta in (0.3, 0.7, jnp.float32(0.5)):
        sample(
            eps_fn,
            sched,
            jax.random.key(0),
            (2,),
            context=jnp.float32(0.1),
            sampler=DDIM(5, eta=eta),
            **kw,
        )
    assert traces["eps"] == first["eps"] + 1
    # eta = 0 draws no noise: another program.
    sample(eps_fn, sched, jax.random.key(0), (2,), context=jnp.float32(0.1), sampler=DDIM(5), **kw)
    assert traces["eps"] == first["eps"] + 2
    kw["sampler"] = DDIM(5, eta=0.3)
    # A different static argument (shape) does retrace.
    sample(eps_fn, sched, jax.random.key(0), (5,), context=jnp.float32(0.1), **kw)
    assert traces["eps"] == first["eps"] + 3


def test_pytree_eps_fn_new_params_do_not_retrace():
    traces = [0]

    def apply(w, x, t, context):
        traces[0] += 1
        return w * x

    sched = make_schedule("linear", 8)
    out = [
        sample(
            jax.tree_util.Partial(apply, jnp.float32(w)),
            sched,
            jax.random.key(0),
            (3,),
            num_samples=2,
        )
        for w in (0.1, 0.2)
    ]
    assert traces[0] == 1
    assert not np.allclose(np.asarray(out[0]), np.asarray(out[1]))


@pytest.mark.parametrize(("method", "steps", "eta"), [("ddpm", None, 0.0), ("ddim", 3, 0.5)])
def test_jit_and_nonjit_agree(method, steps, eta):
    sched = make_schedule("cosine", 6)
    eps_fn = gaussian_eps(sched, MU, S)
    kw = dict(num_samples=16, sampler=sampler_from_name(method, steps=steps, eta=eta))
    jitted = sample(eps_fn, sched, jax.random.key(3), MU.shape, **kw)
    with jax.disable_jit():
        eager = sample(eps_fn, sched, jax.random.key(3), MU.shape, **kw)
    chex.assert_trees_all_close(jitted, eager, atol=1e-5, rtol=1e-5)


def test_nested_jit_and_vmap_over_keys():
    # Under a user's jit, and vmapped over keys, it is the same function of the key.
    sched = make_schedule("cosine", 6)
    eps_fn = gaussian_eps(sched, MU, S)
    kw = dict(num_samples=16, sampler=DDIM(3, eta=0.5))
    keys = jax.random.split(jax.random.key(4), 2)
    direct = sample(eps_fn, sched, keys[1], MU.shape, **kw)
    outer = jax.jit(lambda k: sample(eps_fn, sched, k, MU.shape, **kw))(keys[1])
    chex.assert_trees_all_close(direct, outer, atol=1e-6)
    vm = jax.vmap(lambda k: sample(eps_fn, sched, k, MU.shape, **kw))(keys)
    chex.assert_trees_all_close(vm[1], direct, atol=1e-6)


def test_shapes_context_and_reproducibility():
    B, F, C = 3, 5, 7
    seen = {}

    def eps_fn(x, t, context):
        seen["x"], seen["t"], seen["c"] = x.shape, (t.shape, t.dtype), context.shape
        return jnp.tanh(x + context.mean(-1)[:, None, None])

    sched = make_schedule("linear", 12)
    ctx = jnp.ones((B, C))
    kw = dict(num_samples=6, context=ctx)
    x = sample(eps_fn, sched, jax.random.key(5), (B, F, 2), **kw)
    chex.assert_shape(x, (6, B, F, 2))
    chex.assert_tree_all_finite(x)
    assert seen == {"x": (B, F, 2), "t": ((), jnp.int32), "c": (B, C)}
    chex.assert_trees_all_equal(x, sample(eps_fn, sched, jax.random.key(5), (B, F, 2), **kw))
    y = sample(eps_fn, sched, jax.random.key(6), (B, F, 2), **kw)
    assert not np.allclose(np.asarray(x), np.asarray(y))
    # The K samples are distinct draws.
    assert not np.allclose(np.asarray(x[0]), np.asarray(x[1]))


def test_final_step_adds_no_noise():
    # One-step schedule: x_0 = a·x_T + b·ε̂ with no noise, even for σ² = β (jnp.where on p < 0).
    sched = make_schedule(betas=[0.3])
    key = jax.random.key(7)
    x_T = jax.random.normal(jax.random.split(key)[0], (4, 3))
    for method in ("ddpm", "ddpm_beta", "ddim"):
        x = sample(
            lambda x, t, c: jnp.zeros_like(x),
            sched,
            key,
            (3,),
            num_samples=4,
            sampler=sampler_from_name(method),
        )
        chex.assert_trees_all_close(x, x_T / np.sqrt(0.7), atol=1e-6)


def test_prepared_path_equals_naive():
    # The hoisting contract: prepare_fn(context) once, eps_fn gets the cache; same samples.
    kx, kc, ke, kctx = jax.random.split(jax.random.key(8), 4)
    H, C, T = 16, 5, 20
    wx, wc = jax.random.normal(kx, (2, H)), jax.random.normal(kc, (C, H))
    emb = jax.random.normal(ke, (T, H))
    wo = jnp.ones((H, 2)) / H
    ctx = jax.random.normal(kctx, (3, C))

    def naive(x, t, context):
        return jnp.tanh(x @ wx + context @ wc + emb[t]) @ wo

    def prepare(context):
        return {"ctx": context @ wc, "emb": emb}

    def prepared(x, t, cache):
        return jnp.tanh(x @ wx + cache["ctx"] + cache["emb"][t]) @ wo

    sched = make_schedule("linear", T)
    kw = dict(num_samples=5, context=ctx)
    a = sample(naive, sched, jax.random.key(9), (3, 2), **kw)
    b = sample(prepared, sched, jax.random.key(9), (3, 2), prepare_fn=prepare, **kw)
    chex.assert_trees_all_close(a, b, atol=1e-5, rtol=1e-5)


@dataclasses.dataclass(frozen=True)
class AddT:
    """A user's own sampler: the protocol's four members, no registry (x_prev = x_t + t)."""

    steps: int
    stochastic = False

    def timesteps(self, num_steps):
        return inference_timesteps(num_steps, self.steps)

    def coefficients(self, schedule, timesteps, prev):
        return {"t": jnp.asarray(timesteps, jnp.float32) * schedule.betas[0] / schedule.betas[0]}

    def update(self, x_t, eps, c, noise):
        assert noise is None
        return x_t + c["t"]


def test_a_users_own_sampler_is_a_small_class():
    sched = make_schedule("linear", 10)
    x = sample(lambda x, t, c: x, sched, jax.random.key(0), (2,), num_samples=3, sampler=AddT(5))
    x_T = jax.random.normal(jax.random.split(jax.random.key(0))[0], (3, 2))
    ts, _ = inference_timesteps(10, 5)
    chex.assert_trees_all_close(x, x_T + ts.sum(), atol=1e-5)


def test_sampler_fields_static_or_traced():
    # Structural fields are treedef metadata; η is a leaf.
    leaves, treedef = jax.tree_util.tree_flatten(DDIM(10, eta=0.5, spacing="leading"))
    assert leaves == [0.5]
    again = jax.tree_util.tree_unflatten(treedef, [jnp.float32(0.25)])
    assert (again.steps, again.spacing, again.stochastic) == (10, "leading", True)
    assert jax.tree_util.tree_leaves(DDPM(20, variance="beta")) == []
    assert not DDIM(10).stochastic and DDIM(10, eta=jnp.float32(0.0)).stochastic
    # A traced eta = 0 draws noise but scales it by 0: the deterministic samples.
    sched = make_schedule("linear", 20)
    f = lambda x, t, c: 0.1 * x  # noqa: E731
    a = sample(f, sched, jax.random.key(1), (3,), num_samples=4, sampler=DDIM(5))
    b = sample(f, sched, jax.random.key(1), (3,), num_samples=4, sampler=DDIM(5, jnp.float32(0)))
    chex.assert_trees_all_close(a, b, atol=1e-6)


def test_vmap_over_eta_equals_separate_calls():
    sched = make_schedule("cosine", 30)
    eps_fn = gaussian_eps(sched, MU, S)

    def run(eta):
        return sample(
            eps_fn, sched, jax.random.key(2), MU.shape, num_samples=8, sampler=DDIM(6, eta)
        )

    etas = jnp.array([0.2, 0.9], jnp.float32)
    stacked = jax.vmap(run)(etas)
    for i, eta in enumerate((0.2, 0.9)):
        # cosine's small ᾱ at the noisiest step amplifies a batched op's last-bit differences
        chex.assert_trees_all_close(stacked[i], run(eta), atol=1e-4, rtol=1e-4)


def test_eps_fn_of_the_wrong_shape_is_refused():
    sched = make_schedule("linear", 10)
    with pytest.raises(
        ValueError, match=r"eps_fn returned shape \(3,\) for an x_t of shape \(2,\)"
    ):
        sample(lambda x, t, c: jnp.zeros(3), sched, jax.random.key(0), (2,), num_samples=2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sampler": "euler"}, "unknown sampler 'euler'"),
        ({"sampler": lambda: DDIM(0)}, "steps must be a positive int"),
        ({"sampler": lambda: DDPM(11)}, r"num_inference_steps must be an int in \[1, 10\]"),
        ({"num_samples": 0}, "num_samples"),
        ({"sampler": lambda: sampler_from_name("ddpm", eta=0.5)}, "DDIM parameter"),
        ({"sampler": lambda: DDIM(5, eta=-1.0)}, "eta must be finite"),
        ({"sampler": lambda: DDIM(5, spacing="random")}, "spacing"),
        ({"sampler": lambda: DDPM(variance="x")}, "variance"),
    ],
)
def test_errors(kwargs, match):
    sched = make_schedule("linear", 10)
    kw = {"num_samples": 2} | kwargs
    with pytest.raises(ValueError, match=match):
        if callable(kw.get("sampler")):
            kw["sampler"] = kw["sampler"]()
        sample(lambda x, t, c: x, sched, jax.random.key(0), (2,), **kw)


@pytest.mark.parametrize("shape", [(1,), (7, 5), (4, 3, 50), (2, 3, 4, 5)])
def test_standard_normal_is_jax_random_normal_bit_for_bit(shape):
    keys = jax.random.split(jax.random.key(11), 3)
    for key in keys:
        chex.assert_trees_all_equal(
            jax.jit(standard_normal, static_argnums=1)(key, shape), jax.random.normal(key, shape)
        )
    batched = jax.jit(jax.vmap(lambda k: standard_normal(k, shape)))(keys)
    chex.assert_trees_all_equal(batched, jax.vmap(lambda k: jax.random.normal(k, shape))(keys))
    # Other key implementations go through jax.random.normal unchanged.
    rbg = jax.random.key(0, impl="rbg")
    chex.assert_trees_all_equal(standard_normal(rbg, shape), jax.random.normal(rbg, shape))


def test_sampler_noise_uses_unrolled_hash_on_cpu():
    sched = make_schedule("linear", 4)
    jaxpr = str(
        jax.make_jaxpr(
            lambda k: sample(lambda x, t, c: x, sched, k, (3,), num_samples=2, sampler=DDPM())
        )(jax.random.key(0))
    )
    # On CPU the noise comes from the unrolled hash, not jax.random's random_bits primitive.
    if jax.default_backend() == "cpu" and jax.config.jax_threefry_partitionable:
        assert "random_bits" not in jaxpr
    else:
        assert "random_bits" in jaxpr
    # Same samples as drawing the noise with jax.random.normal (the predrawn path vmaps it).
    a = sample(lambda x, t, c: 0.1 * x, sched, jax.random.key(1), (3,), num_samples=2)
    b = sample(
        lambda x, t, c: 0.1 * x, sched, jax.random.key(1), (3,), num_samples=2, predraw_noise=True
    )
    chex.assert_trees_all_close(a, b, atol=1e-6)


@pytest.mark.parametrize("method", ["ddpm", "ddim"])
def test_clip_denoised_is_exact_where_it_does_not_bind(method):
    # The data lie within ±4 (MU ± 3.2 s at most), so a bound of 50 never binds before the
    # last steps' x̂_0 — the clipped sampler gives the same samples (same key) to float error.
    sched = make_schedule("linear", 100)
    eps = gaussian_eps(sched, MU, S)
    kw = dict(num_samples=64, sampler=DDPM() if method == "ddpm" else DDIM(20))
    plain = sample(eps, sched, jax.random.key(3), MU.shape, **kw)
    clipped = sample(clip_denoised(eps, sched, 50.0), sched, jax.random.key(3), MU.shape, **kw)
    chex.assert_trees_all_close(clipped, plain, atol=2e-4, rtol=1e-4)


def test_clip_denoised_bounds_a_bad_estimator():
    # ε̂ = 0 implies x̂_0 = x_t / √ᾱ_t, which the cosine schedule's tiny ᾱ_Γ blows up by
    # ~10²; deterministic DDIM returns x̂_0 at its last step, so the clip bounds the output.
    sched = make_schedule("cosine", 100)

    def zero_eps(x, t, context):
        return jnp.zeros_like(x)

    kw = dict(num_samples=256, sampler=DDIM(10))
    wild = sample(zero_eps, sched, jax.random.key(4), MU.shape, **kw)
    tame = sample(clip_denoised(zero_eps, sched, 3.0), sched, jax.random.key(4), MU.shape, **kw)
    assert float(jnp.max(jnp.abs(wild))) > 30.0
    assert float(jnp.max(jnp.abs(tame))) <= 3.0 + 1e-5
    assert bool(jnp.all(jnp.isfinite(tame)))


@pytest.mark.parametrize(
    "wrap",
    [
        lambda fn, sched: clip_denoised(fn, sched, 2.0),
        lambda fn, sched: as_eps(fn, sched, "v"),
    ],
    ids=["clip_denoised", "as_eps"],
)
def test_wrapped_eps_pytree_does_not_retrace(wrap):
    sched = make_schedule("linear", 50)
    f = jax.jit(lambda e, k: sample(e, sched, k, MU.shape, num_samples=2, sampler=DDIM(5)))
    traces = []

    def eps_fn(w, x, t, context):
        traces.append(1)
        return w * x

    for w in (0.1, 0.2):
        e = wrap(jax.tree_util.Partial(eps_fn, jnp.float32(w)), sched)
        jax.block_until_ready(f(e, jax.random.key(0)))
    assert len(traces) == 1


@pytest.mark.parametrize("prediction", PREDICTIONS)
@pytest.mark.parametrize("method", ["ddpm", "ddim"])
def test_as_eps_samples_like_the_eps_oracle(method, prediction):
    # The three oracles are one function of x_t in three parametrizations, so through as_eps
    # every sampler takes the same steps from the same key.
    sched = make_schedule("linear", 100)
    kw = dict(num_samples=64, sampler=DDPM() if method == "ddpm" else DDIM(20))
    ref = sample(gaussian_eps(sched, MU, S), sched, jax.random.key(5), MU.shape, **kw)
    fn = as_eps(gaussian_oracle(sched, MU, S, prediction), sched, prediction)
    got = sample(fn, sched, jax.random.key(5), MU.shape, **kw)
    chex.assert_trees_all_close(got, ref, atol=2e-3, rtol=1e-3)


def test_as_eps_of_a_constant_x0_lands_on_it():
    # A denoiser that always says x̂_0 = c: deterministic DDIM returns x̂_0 at its last step.
    sched = make_schedule("linear", 100)
    c = jnp.asarray(MU, jnp.float32)
    fn = as_eps(lambda x, t, context: c, sched, "x0")
    out = sample(fn, sched, jax.random.key(6), MU.shape, num_samples=8, sampler=DDIM(10))
    chex.assert_trees_all_close(out, jnp.broadcast_to(c, out.shape), atol=1e-4)
