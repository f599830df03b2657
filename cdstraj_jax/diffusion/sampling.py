"""Reverse diffusion: K-sample sampling as one jitted ``lax.scan``.

The reverse loop (paper: ``Ĉ_k^Γ ~ N(0, I)``, then for ``δ = Γ, …, 1``
``Ĉ_k^{δ−1} = (Ĉ_k^δ − (1−α_δ)/√(1−ᾱ_δ) ε_θ(Ĉ_k^δ, δ, c)) / √α_δ + σ_δ z``) is written once,
generically, in :func:`sample`; a *sampler* value (:mod:`cdstraj_jax.diffusion.samplers`:
``DDPM()``, ``DDIM(steps=10, eta=0.0)`` or a user's own class with the same protocol) supplies
the visited steps, per-step coefficients and the update rule.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cdstraj_jax.diffusion.samplers import DDPM, Sampler, sampler_from_name
from cdstraj_jax.diffusion.schedules import Schedule

__all__ = ["merge_static", "sample", "split_sampler", "split_static", "standard_normal"]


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


def split_static(obj) -> tuple[list, _Static]:
    """``obj``'s array leaves (to pass to ``jit`` as traced arguments) and everything else
    (its treedef and non-array leaves: static, hashable); :func:`merge_static` inverts it."""
    leaves, treedef = jax.tree_util.tree_flatten(obj)
    dynamic = [leaf if _is_array(leaf) else None for leaf in leaves]
    static = tuple(None if _is_array(leaf) else leaf for leaf in leaves)
    return dynamic, _Static(treedef, static)


def merge_static(dynamic: list, static: _Static):
    """The object :func:`split_static` split."""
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


def _traced_numbers(sampler):
    """``sampler`` with its Python-number leaves as float32 arrays, so they are traced (a sweep
    over η compiles once); its static fields stay in the treedef."""

    def leaf(x):
        if isinstance(x, numbers.Real) and not isinstance(x, bool):
            return jnp.asarray(x, jnp.float32)
        return x

    return jax.tree.map(leaf, sampler)


def split_sampler(sampler) -> tuple[list, _Static]:
    """:func:`split_static` of a sampler with its Python numbers made arrays: its numeric
    fields (η) are traced, its structure static, wherever a jitted function takes it."""
    return split_static(_traced_numbers(sampler))


@functools.partial(
    jax.jit,
    static_argnames=(
        "fn_static",
        "prep_static",
        "sampler_static",
        "shape",
        "num_samples",
        "unroll",
        "predraw_noise",
    ),
)
def _sample_jit(
    fn_dynamic,
    prep_dynamic,
    sampler_dynamic,
    schedule,
    key,
    context,
    *,
    fn_static,
    prep_static,
    sampler_static,
    shape,
    num_samples,
    unroll,
    predraw_noise,
):
    eps_fn = merge_static(fn_dynamic, fn_static)
    prepare_fn = None if prep_static is None else merge_static(prep_dynamic, prep_static)
    sampler = merge_static(sampler_dynamic, sampler_static)

    timesteps, prev = sampler.timesteps(schedule.num_steps)
    coeffs = sampler.coefficients(schedule, timesteps, prev)
    stochastic = bool(sampler.stochastic)
    dtype = schedule.betas.dtype

    key_init, key_steps = jax.random.split(key)
    x = standard_normal(key_init, (num_samples, *shape), dtype)  # Ĉ^Γ_k ~ N(0, I)
    cond = context if prepare_fn is None else prepare_fn(context)  # once, outside the scan
    eps_k = jax.vmap(eps_fn, in_axes=(0, None, None))  # K samples share the context

    n_steps = len(timesteps)
    step_keys = jax.random.split(key_steps, n_steps)
    if stochastic and predraw_noise:
        # Same numbers as drawing inside the loop (each step's noise comes from its own key),
        # generated in one large op before the scan.
        noise_xs = jax.vmap(lambda k: standard_normal(k, x.shape, x.dtype))(step_keys)
    else:
        noise_xs = step_keys

    def body(x_t, step):
        t, coeff, noise = step
        eps = eps_k(x_t, t, cond)
        if eps.shape != x_t.shape:
            raise ValueError(
                f"eps_fn returned shape {tuple(eps.shape[1:])} for an x_t of shape "
                f"{tuple(x_t.shape[1:])}; it must return its input's shape"
            )
        if not stochastic:
            noise = None
        elif not predraw_noise:
            noise = standard_normal(noise, x_t.shape, x_t.dtype)
        return sampler.update(x_t, eps, coeff, noise).astype(x_t.dtype), None

    xs = (jnp.asarray(timesteps), coeffs, noise_xs)
    x0, _ = lax.scan(body, x, xs, unroll=unroll)
    return x0


def sample(
    eps_fn: Callable[[jax.Array, jax.Array, Any], jax.Array],
    schedule: Schedule,
    key: jax.Array,
    shape: tuple[int, ...],
    *,
    num_samples: int,
    sampler: Sampler | str | None = None,
    context: Any = None,
    prepare_fn: Callable[[Any], Any] | None = None,
    unroll: int = 1,
    predraw_noise: bool = False,
) -> jax.Array:
    """Draw ``num_samples`` i.i.d. samples by reverse diffusion from ``x_{Γ−1} ~ N(0, I)``.

    Implements, for each of the ``K = num_samples`` units ``Ĉ_k^Γ ~ N(0, I)`` and each step
    ``t`` the sampler visits (descending), ``x_prev = update(x_t, ε_θ(x_t, t, c), coeffs_t,
    z_t)``: for ``DDPM()`` the paper's ``Ĉ_k^{δ−1} = (Ĉ_k^δ − (1−α_δ)/√(1−ᾱ_δ) ε_θ)/√α_δ +
    σ_δ z`` with the posterior σ. The loop is one ``lax.scan``; the whole function is jitted.
    Static (another value compiles again): ``shape``, ``num_samples``, the sampler's
    structural fields, ``unroll``, ``predraw_noise`` and the structure of ``eps_fn``,
    ``prepare_fn`` and ``context``. Traced: the schedule's arrays, the key, the context, the
    array leaves of ``eps_fn``/``prepare_fn`` (e.g. ``jax.tree_util.Partial(apply, params)``)
    and the sampler's numeric fields (η, even given as a Python float). So a second call with
    new parameters, another schedule of the same ``Γ`` or another η does not retrace, and
    each of them can be ``vmap``-ped.

    Randomness: ``key`` is split once into ``(key_init, key_steps)``; ``key_steps`` is split
    into one key per visited step, scanned over; each step draws its ``[K, *shape]`` noise from
    its own key. The result is a deterministic function of ``key``.

    Args:
        eps_fn: ``eps_fn(x_t, t, context) -> ε̂``, pure, with ``x_t`` of shape ``shape`` (one
            sample; it is ``vmap``-ed over the K samples with the context shared) and ``t`` a
            scalar int32 timestep in ``[0, Γ)``. It must return ``x_t``'s shape. May be a
            PyTree (its array leaves are traced).
        schedule: the noise schedule.
        key: a PRNG key (``jax.random.key``).
        shape: the shape of one sample, e.g. ``(B, F, 2)``.
        num_samples: ``K``.
        sampler: a sampler value (:class:`~cdstraj_jax.diffusion.samplers.DDPM`,
            :class:`~cdstraj_jax.diffusion.samplers.DDIM`, or one's own), or a name for
            :func:`~cdstraj_jax.diffusion.samplers.sampler_from_name`; ``None``: ``DDPM()``,
            every step.
        context: the conditioning PyTree (e.g. ``[B, C]`` features), shared by all samples.
        prepare_fn: optional ``prepare_fn(context) -> cache`` evaluated once, outside the scan;
            ``eps_fn`` then receives ``cache`` in place of ``context``. Use it to hoist work that
            does not change across steps or samples. May be a PyTree.
        unroll: ``lax.scan`` unroll factor.
        predraw_noise: draw every step's noise before the scan (``[S, K, *shape]``, the same
            numbers as drawing them step by step). Off by default: on CPU drawing inside the
            step, while the data is in cache, measured faster.

    Returns:
        ``[num_samples, *shape]`` samples ``x_0``.

    Raises:
        ValueError: an unknown sampler name, a sampler with more steps than ``Γ``, a bad
            ``num_samples``, or an ``eps_fn`` that does not return its input's shape.
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)):
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    if num_samples < 1:
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    if sampler is None:
        sampler = DDPM()
    elif isinstance(sampler, str):
        sampler = sampler_from_name(sampler)
    sampler.timesteps(schedule.num_steps)  # validates steps <= Γ before tracing
    fn_dynamic, fn_static = split_static(eps_fn)
    if prepare_fn is None:
        prep_dynamic, prep_static = None, None
    else:
        prep_dynamic, prep_static = split_static(prepare_fn)
    sampler_dynamic, sampler_static = split_sampler(sampler)
    return _sample_jit(
        fn_dynamic,
        prep_dynamic,
        sampler_dynamic,
        schedule,
        key,
        context,
        fn_static=fn_static,
        prep_static=prep_static,
        sampler_static=sampler_static,
        shape=tuple(int(d) for d in shape),
        num_samples=int(num_samples),
        unroll=int(unroll),
        predraw_noise=bool(predraw_noise),
    )
