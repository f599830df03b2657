"""Reverse diffusion: K-sample DDPM / DDIM sampling as one jitted ``lax.scan``.

The reverse loop (paper: ``Ĉ_k^Γ ~ N(0, I)``, then for ``δ = Γ, …, 1``
``Ĉ_k^{δ−1} = (Ĉ_k^δ − (1−α_δ)/√(1−ᾱ_δ) ε_θ(Ĉ_k^δ, δ, c)) / √α_δ + σ_δ z``) is written once,
generically, in :func:`sample`; a *sampler* only supplies per-step coefficients and the update
rule. Samplers are looked up by name in :data:`SAMPLERS`, so a new one is one
:func:`register_sampler` call::

    def my_factory(schedule, timesteps, prev_timesteps, eta):
        coeffs = {...}  # PyTree of [S] arrays, one entry per reverse step
        return Sampler(coeffs=coeffs, update=my_update, stochastic=True)

    register_sampler("mine", my_factory)

``timesteps``/``prev_timesteps`` are static NumPy ``int`` arrays (descending; ``prev = −1``
marks the final step, where ``ᾱ_{−1} = 1``); ``update(x_t, eps, coeffs_i, noise_i)`` is pure and
elementwise-broadcastable. Both built-in samplers are affine, ``x_prev = a·x_t + b·ε̂ + c·z``,
with ``a, b, c`` computed once outside the scan.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cdstraj_jax.diffusion.schedules import Schedule
from cdstraj_jax.errors import InputError

__all__ = [
    "SAMPLERS",
    "Sampler",
    "affine_update",
    "ddim_sampler",
    "ddpm_sampler",
    "inference_timesteps",
    "TIMESTEP_SPACINGS",
    "register_sampler",
    "sample",
    "standard_normal",
]


class Sampler(NamedTuple):
    """What a sampler factory returns.

    Attributes:
        coeffs: a PyTree of arrays with leading axis ``S`` (one slice per reverse step, in the
            order the steps run), scanned over together with the timesteps.
        update: ``update(x_t, eps, coeffs_i, noise_i) -> x_prev``; pure. ``noise_i`` is a
            standard normal array of ``x_t``'s shape, or ``None`` when ``stochastic`` is false.
        stochastic: whether ``update`` uses noise (static). When false no noise is drawn.
    """

    coeffs: Any
    update: Callable[[jax.Array, jax.Array, Any, jax.Array | None], jax.Array]
    stochastic: bool


SamplerFactory = Callable[[Schedule, np.ndarray, np.ndarray, Any], Sampler]

SAMPLERS: dict[str, SamplerFactory] = {}
"""Registry ``name -> factory(schedule, timesteps, prev_timesteps, eta) -> Sampler``."""


def register_sampler(name: str, factory: SamplerFactory, *, overwrite: bool = False) -> None:
    """Register a sampler factory under ``name`` (the ``method`` argument of :func:`sample`).

    Args:
        name: the method name.
        factory: ``factory(schedule, timesteps, prev_timesteps, eta) -> Sampler``. ``eta`` is a
            Python float when the caller passed one (so the factory may branch on it), else a
            traced scalar.
        overwrite: allow replacing an existing entry.

    Raises:
        InputError: if ``name`` is taken and ``overwrite`` is false.
    """
    if name in SAMPLERS and not overwrite:
        raise InputError(None, f"sampler {name!r} is already registered")
    SAMPLERS[name] = factory


# --------------------------------------------------------------------------------------------
# Timesteps.
# --------------------------------------------------------------------------------------------

TIMESTEP_SPACINGS = ("trailing", "leading", "linspace")
"""The ``timestep_spacing`` values of :func:`inference_timesteps`."""


def inference_timesteps(
    num_steps: int, num_inference_steps: int | None = None, spacing: str = "trailing"
) -> tuple[np.ndarray, np.ndarray]:
    """The (strided) timesteps a reverse pass visits, and each one's predecessor.

    Args:
        num_steps: ``Γ`` of the schedule.
        num_inference_steps: ``S ≤ Γ``; ``None`` means ``Γ`` (every step).
        spacing: ``"trailing"`` (default; ``t_i = ⌊Γ − iΓ/S⌉ − 1``, so the first step is always
            ``Γ − 1`` where ``x ~ N(0, I)`` is assumed; Lin et al. 2024), ``"leading"``
            (``t_i = (S − 1 − i)⌊Γ/S⌋``, the DDIM paper's), or ``"linspace"`` (both ends).

    Returns:
        ``(timesteps, prev_timesteps)``: int32 arrays of length ``S``, ``timesteps`` strictly
        descending, ``prev_timesteps[i] = timesteps[i + 1]`` and ``−1`` for the last step.
        With ``S == Γ`` every spacing gives ``Γ−1, …, 0``.

    Raises:
        InputError: on ``S`` outside ``[1, Γ]`` or an unknown spacing.
    """
    n = num_steps
    s = n if num_inference_steps is None else num_inference_steps
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 1 <= s <= n:
        raise InputError(
            None, f"num_inference_steps must be an int in [1, {n}], got {num_inference_steps!r}"
        )
    i = np.arange(s)
    if spacing == "trailing":
        t = np.floor(n - i * (n / s) + 0.5).astype(np.int64) - 1
    elif spacing == "leading":
        t = (s - 1 - i) * (n // s)
    elif spacing == "linspace":
        t = np.floor(np.linspace(n - 1, 0, s) + 0.5).astype(np.int64)
    else:
        raise InputError(None, f"unknown timestep spacing {spacing!r}; known: {TIMESTEP_SPACINGS}")
    assert np.all(np.diff(t) < 0) and t[0] <= n - 1 and t[-1] >= 0, t
    prev = np.concatenate([t[1:], [-1]])
    return t.astype(np.int32), prev.astype(np.int32)


# --------------------------------------------------------------------------------------------
# Built-in samplers.
# --------------------------------------------------------------------------------------------


def affine_update(x_t: jax.Array, eps: jax.Array, c: dict, noise: jax.Array | None) -> jax.Array:
    """``x_prev = a·x_t + b·ε̂ (+ c·z)``, the update of every built-in sampler."""
    out = c["a"] * x_t + c["b"] * eps
    if noise is not None:
        out = out + c["c"] * noise
    return out


def _gather(schedule: Schedule, timesteps: np.ndarray, prev: np.ndarray):
    """``log ᾱ_t``, ``log ᾱ_prev`` and the final-step mask for the visited steps.

    Products of alphas are formed as ``exp(Σ log1p(−β))`` and ``1 − ᾱ`` as ``−expm1(log ᾱ)``,
    so that ``1 − ᾱ_t ≈ β_0`` near ``t = 0`` and ``1 − ᾱ_t/ᾱ_prev`` keep full float32 accuracy.
    """
    log_ab = jnp.cumsum(jnp.log1p(-schedule.betas))
    has_prev = jnp.asarray(prev >= 0)
    log_ab_t = log_ab[jnp.asarray(timesteps)]
    log_ab_p = jnp.where(has_prev, log_ab[jnp.asarray(np.maximum(prev, 0))], 0.0)
    return log_ab_t, log_ab_p, has_prev


def ddpm_sampler(variance: str = "posterior") -> SamplerFactory:
    """Factory of ancestral DDPM sampling (Ho et al. 2020, Alg. 2), respaced when ``S < Γ``.

    For a visited step ``t`` with predecessor ``p`` (``p = t − 1`` without striding) let
    ``ᾱ'_t = ᾱ_t/ᾱ_p``, ``β'_t = 1 − ᾱ'_t`` (Nichol & Dhariwal's respacing; ``= α_t, β_t`` when
    ``p = t − 1``). The step is::

        x_p = (x_t − β'_t / √(1 − ᾱ_t) · ε̂) / √ᾱ'_t + σ_t z,   z ~ N(0, I)

    with ``σ²_t = β'_t (1 − ᾱ_p)/(1 − ᾱ_t)`` (``variance="posterior"``, the variance of
    ``q(x_p | x_t, x_0)``) or ``σ²_t = β'_t`` (``variance="beta"``: the paper's
    ``√(1 − α_δ) z``). No noise is added at the final step (``jnp.where`` on ``p < 0``).

    Args:
        variance: ``"posterior"`` or ``"beta"``.

    Returns:
        A factory for :func:`register_sampler`.
    """
    if variance not in ("posterior", "beta"):
        raise InputError(None, f"DDPM variance must be 'posterior' or 'beta', got {variance!r}")

    def factory(schedule, timesteps, prev, eta):
        if isinstance(eta, numbers.Real) and eta != 0.0:
            raise InputError(None, f"eta={eta} is a DDIM parameter; DDPM takes none")
        log_ab_t, log_ab_p, has_prev = _gather(schedule, timesteps, prev)
        log_alpha = log_ab_t - log_ab_p  # log ᾱ'_t
        beta = -jnp.expm1(log_alpha)  # β'_t
        one_minus_ab_t = -jnp.expm1(log_ab_t)
        if variance == "posterior":
            var = beta * (-jnp.expm1(log_ab_p)) / one_minus_ab_t
        else:
            var = beta
        coeffs = {
            "a": jnp.exp(-0.5 * log_alpha),
            "b": -beta * jnp.exp(-0.5 * log_alpha) / jnp.sqrt(one_minus_ab_t),
            "c": jnp.where(has_prev, jnp.sqrt(var), 0.0),
        }
        return Sampler(coeffs=coeffs, update=affine_update, stochastic=True)

    return factory


def ddim_sampler(schedule, timesteps, prev, eta) -> Sampler:
    """Factory of DDIM sampling (Song et al. 2021, eq. 12) over the visited steps.

    With ``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂)/√ᾱ_t`` and
    ``σ_t = η √((1 − ᾱ_p)/(1 − ᾱ_t)) √(1 − ᾱ_t/ᾱ_p)``::

        x_p = √ᾱ_p x̂_0 + √(1 − ᾱ_p − σ_t²) ε̂ + σ_t z

    ``η = 0`` is the deterministic DDIM (no noise is drawn when ``eta`` is a Python 0);
    ``η = 1`` with every step visited is exactly the DDPM posterior-variance step. At the final
    step (``ᾱ_p = 1``) the result is ``x̂_0``. Written as ``a·x_t + b·ε̂ + c·z`` with
    ``a = √(ᾱ_p/ᾱ_t)``, ``b = √(1 − ᾱ_p − σ²) − √(ᾱ_p/ᾱ_t) √(1 − ᾱ_t)``, ``c = σ``.
    """
    log_ab_t, log_ab_p, has_prev = _gather(schedule, timesteps, prev)
    one_minus_ab_t = -jnp.expm1(log_ab_t)
    one_minus_ab_p = -jnp.expm1(log_ab_p)
    beta = -jnp.expm1(log_ab_t - log_ab_p)  # 1 − ᾱ_t/ᾱ_p
    deterministic = isinstance(eta, numbers.Real) and eta == 0.0
    eta = jnp.asarray(eta, dtype=log_ab_t.dtype)
    var = jnp.where(has_prev, eta**2 * one_minus_ab_p / one_minus_ab_t * beta, 0.0)
    ratio = jnp.exp(0.5 * (log_ab_p - log_ab_t))  # √(ᾱ_p/ᾱ_t)
    coeffs = {
        "a": ratio,
        "b": jnp.sqrt(jnp.maximum(one_minus_ab_p - var, 0.0)) - ratio * jnp.sqrt(one_minus_ab_t),
        "c": jnp.sqrt(var),
    }
    return Sampler(coeffs=coeffs, update=affine_update, stochastic=not deterministic)


register_sampler("ddpm", ddpm_sampler("posterior"))
register_sampler("ddpm_beta", ddpm_sampler("beta"))
register_sampler("ddim", ddim_sampler)


# --------------------------------------------------------------------------------------------
# Static/dynamic split of callables, so a PyTree eps_fn (e.g. jax.tree_util.Partial(apply,
# params)) passes its arrays to jit as arguments rather than baking them in as constants.
# --------------------------------------------------------------------------------------------


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


@dataclasses.dataclass(frozen=True)
class _Static:
    treedef: Any
    leaves: tuple

    def __hash__(self):
        return hash((self.treedef, self.leaves))

    def __eq__(self, other):
        return (
            isinstance(other, _Static)
            and self.treedef == other.treedef
            and len(self.leaves) == len(other.leaves)
            and all(a is b or a == b for a, b in zip(self.leaves, other.leaves, strict=True))
        )


def _split(obj):
    leaves, treedef = jax.tree_util.tree_flatten(obj)
    dynamic = [leaf if _is_array(leaf) else None for leaf in leaves]
    static = tuple(None if _is_array(leaf) else leaf for leaf in leaves)
    return dynamic, _Static(treedef, static)


def _merge(dynamic, static: _Static):
    leaves = [d if s is None else s for d, s in zip(dynamic, static.leaves, strict=True)]
    return jax.tree_util.tree_unflatten(static.treedef, leaves)


# --------------------------------------------------------------------------------------------
# Gaussian noise. On CPU, JAX lowers the threefry2x32 hash as a rolled 5-iteration while loop
# (to keep compile times short), which XLA cannot fuse; drawing the sampler's noise is then a
# large share of a step. ``standard_normal`` computes exactly the same numbers as
# ``jax.random.normal`` for a threefry2x32 key (same counters, hash, bits-to-float map and
# inverse-erf transform) with the hash unrolled, so it fuses into one vectorised loop.
# tests/test_diffusion_sampling.py checks the bit-for-bit equality.
# --------------------------------------------------------------------------------------------

_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _rotl32(x: jax.Array, r: int) -> jax.Array:
    return lax.shift_left(x, np.uint32(r)) | lax.shift_right_logical(x, np.uint32(32 - r))


def _threefry2x32_unrolled(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds (Salmon et al. 2011), as ``jax.random`` computes it."""
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = x0 ^ _rotl32(x1, r)
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def _fast_normal_applies(key, shape, dtype) -> bool:
    return (
        jax.default_backend() == "cpu"
        and jax.config.jax_threefry_partitionable
        and jnp.dtype(dtype) == jnp.float32
        and jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
        and key.shape == ()
        and str(jax.random.key_impl(key)) == "threefry2x32"
        and 0 < math.prod(shape) < 2**32
    )


def standard_normal(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
    """``jax.random.normal(key, shape, dtype)``, bit for bit; faster on CPU for threefry keys.

    Args:
        key: a scalar PRNG key.
        shape: output shape.
        dtype: a floating dtype.

    Returns:
        Standard normal samples, identical to ``jax.random.normal(key, shape, dtype)``.
    """
    shape = tuple(shape)
    if not _fast_normal_applies(key, shape, dtype):
        return jax.random.normal(key, shape, dtype)
    kd = jax.random.key_data(key)
    counts = lax.iota(jnp.uint32, math.prod(shape)).reshape(shape)  # low word; high word 0
    b0, b1 = _threefry2x32_unrolled(kd[0], kd[1], jnp.zeros_like(counts), counts)
    bits = b0 ^ b1
    # uniform in [lo, 1) from the 23 mantissa bits, lo = nextafter(−1, 0); then √2 erf⁻¹(u).
    floats = lax.bitcast_convert_type(
        lax.shift_right_logical(bits, np.uint32(9)) | np.uint32(0x3F800000), jnp.float32
    ) - np.float32(1.0)
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0), dtype=np.float32)
    u = lax.max(lo, floats * (np.float32(1.0) - lo) + lo)
    return np.float32(np.sqrt(2.0)) * lax.erf_inv(u)


# --------------------------------------------------------------------------------------------
# The sampler loop.
# --------------------------------------------------------------------------------------------


@functools.partial(
    jax.jit,
    static_argnames=(
        "fn_static",
        "prep_static",
        "shape",
        "num_samples",
        "method",
        "num_inference_steps",
        "timestep_spacing",
        "eta_static",
        "unroll",
        "predraw_noise",
    ),
)
def _sample_jit(
    fn_dynamic,
    prep_dynamic,
    schedule,
    key,
    context,
    eta_dynamic,
    *,
    fn_static,
    prep_static,
    shape,
    num_samples,
    method,
    num_inference_steps,
    timestep_spacing,
    eta_static,
    unroll,
    predraw_noise,
):
    eps_fn = _merge(fn_dynamic, fn_static)
    prepare_fn = None if prep_static is None else _merge(prep_dynamic, prep_static)
    eta = eta_static if eta_static is not None else eta_dynamic

    timesteps, prev = inference_timesteps(schedule.num_steps, num_inference_steps, timestep_spacing)
    sampler = SAMPLERS[method](schedule, timesteps, prev, eta)
    dtype = schedule.betas.dtype

    key_init, key_steps = jax.random.split(key)
    x = standard_normal(key_init, (num_samples, *shape), dtype)  # Ĉ^Γ_k ~ N(0, I)
    cond = context if prepare_fn is None else prepare_fn(context)  # once, outside the scan
    eps_k = jax.vmap(eps_fn, in_axes=(0, None, None))  # K samples share the context

    n_steps = len(timesteps)
    step_keys = jax.random.split(key_steps, n_steps)
    if sampler.stochastic and predraw_noise:
        # Same numbers as drawing inside the loop (each step's noise comes from its own key),
        # generated in one large op before the scan.
        noise_all = jax.vmap(lambda k: standard_normal(k, x.shape, x.dtype))(step_keys)
        noise_xs = noise_all
    else:
        noise_xs = step_keys

    def body(x_t, step):
        t, coeff, noise = step
        eps = eps_k(x_t, t, cond)
        if not sampler.stochastic:
            noise = None
        elif not predraw_noise:
            noise = standard_normal(noise, x_t.shape, x_t.dtype)
        return sampler.update(x_t, eps, coeff, noise).astype(x_t.dtype), None

    xs = (jnp.asarray(timesteps), sampler.coeffs, noise_xs)
    x0, _ = lax.scan(body, x, xs, unroll=unroll)
    return x0


def sample(
    eps_fn: Callable[[jax.Array, jax.Array, Any], jax.Array],
    schedule: Schedule,
    key: jax.Array,
    shape: tuple[int, ...],
    *,
    num_samples: int,
    context: Any = None,
    method: str = "ddpm",
    num_inference_steps: int | None = None,
    eta: float | jax.Array = 0.0,
    prepare_fn: Callable[[Any], Any] | None = None,
    timestep_spacing: str = "trailing",
    unroll: int = 1,
    predraw_noise: bool = False,
) -> jax.Array:
    """Draw ``num_samples`` i.i.d. samples by reverse diffusion from ``x_{Γ−1} ~ N(0, I)``.

    Implements, for each of the ``K = num_samples`` units ``Ĉ_k^Γ ~ N(0, I)`` and each visited
    step ``t`` (descending), ``x_prev = update(x_t, ε_θ(x_t, t, c), coeffs_t, z_t)`` — for
    ``method="ddpm"`` the paper's
    ``Ĉ_k^{δ−1} = (Ĉ_k^δ − (1−α_δ)/√(1−ᾱ_δ) ε_θ)/√α_δ + σ_δ z`` with the posterior σ (see
    :func:`ddpm_sampler`, :func:`ddim_sampler`). The loop is one ``lax.scan``; the whole
    function is jitted with ``shape``, ``num_samples``, ``method``, ``num_inference_steps``,
    ``timestep_spacing``, ``unroll`` and a Python-float ``eta`` static. Calling it again with
    the same static arguments, the same ``eps_fn``/``prepare_fn`` objects (or PyTrees of the same
    structure, e.g. ``jax.tree_util.Partial(apply, params)`` with new params) and
    same-shaped arrays does not retrace.

    Randomness: ``key`` is split once into ``(key_init, key_steps)``; ``key_steps`` is split
    into one key per visited step, scanned over; each step draws its ``[K, *shape]`` noise from
    its own key. The result is a deterministic function of ``key``.

    Args:
        eps_fn: ``eps_fn(x_t, t, context) -> ε̂``, pure, with ``x_t`` of shape ``shape`` (one
            sample; it is ``vmap``-ed over the K samples with the context shared) and ``t`` a
            scalar int32 timestep in ``[0, Γ)``. May be a PyTree (its array leaves are traced).
        schedule: the noise schedule.
        key: a PRNG key (``jax.random.key``).
        shape: the shape of one sample, e.g. ``(B, F, 2)``.
        num_samples: ``K``.
        context: the conditioning PyTree (e.g. ``[B, C]`` features), shared by all samples.
        method: a name in :data:`SAMPLERS`: ``"ddpm"`` (posterior variance), ``"ddpm_beta"``
            (σ² = β), ``"ddim"``.
        num_inference_steps: ``S`` visited steps (strided with ``timestep_spacing``); ``None``
            for all ``Γ``.
        eta: DDIM's η (0: deterministic). A Python float is static (no noise is drawn for
            0); pass a JAX scalar to sweep η without recompiling.
        prepare_fn: optional ``prepare_fn(context) -> cache`` evaluated once, outside the scan;
            ``eps_fn`` then receives ``cache`` in place of ``context``. Use it to hoist work that
            does not change across steps or samples (context projections, a ``[Γ, H]`` table of
            step-embedding projections). May be a PyTree.
        timestep_spacing: see :func:`inference_timesteps`.
        unroll: ``lax.scan`` unroll factor.
        predraw_noise: draw every step's noise before the scan (``[S, K, *shape]``, the same
            numbers as drawing them step by step). Off by default: on CPU drawing inside the
            step, while the data is in cache, measured faster.

    Returns:
        ``[num_samples, *shape]`` samples ``x_0``.

    Raises:
        InputError: on an unknown method, bad ``num_samples`` or ``num_inference_steps``.
    """
    if method not in SAMPLERS:
        raise InputError(None, f"unknown sampling method {method!r}; known: {sorted(SAMPLERS)}")
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)):
        raise InputError(None, f"num_samples must be a positive int, got {num_samples!r}")
    if num_samples < 1:
        raise InputError(None, f"num_samples must be a positive int, got {num_samples!r}")
    inference_timesteps(schedule.num_steps, num_inference_steps, timestep_spacing)  # validate
    if isinstance(eta, numbers.Real):
        if not math.isfinite(eta) or eta < 0:
            raise InputError(None, f"eta must be finite and >= 0, got {eta!r}")
        eta_static, eta_dynamic = float(eta), None
    else:
        eta_static, eta_dynamic = None, eta
    fn_dynamic, fn_static = _split(eps_fn)
    if prepare_fn is None:
        prep_dynamic, prep_static = None, None
    else:
        prep_dynamic, prep_static = _split(prepare_fn)
    return _sample_jit(
        fn_dynamic,
        prep_dynamic,
        schedule,
        key,
        context,
        eta_dynamic,
        fn_static=fn_static,
        prep_static=prep_static,
        shape=tuple(int(d) for d in shape),
        num_samples=int(num_samples),
        method=method,
        num_inference_steps=None if num_inference_steps is None else int(num_inference_steps),
        timestep_spacing=timestep_spacing,
        eta_static=eta_static,
        unroll=int(unroll),
        predraw_noise=bool(predraw_noise),
    )
