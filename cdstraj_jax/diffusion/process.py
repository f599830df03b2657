"""Forward process, posterior, parametrizations and the denoising loss of the diffusion.

All functions are pure and shape-polymorphic. A timestep argument ``t`` is an integer array
(``0 ≤ t < num_steps``, paper step ``δ = t + 1``) that is either a scalar or indexes the leading
(batch) axes of the data: ``t.shape == x.shape[:t.ndim]``. Schedule coefficients gathered at
``t`` are broadcast over the remaining trailing axes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from cdstraj_jax.diffusion.schedules import Schedule

__all__ = [
    "PREDICTIONS",
    "as_eps",
    "denoising_loss",
    "eps_from_prediction",
    "eps_loss",
    "extract",
    "posterior",
    "predict_x0",
    "prediction_target",
    "q_sample",
]

PREDICTIONS = ("eps", "x0", "v")
"""What the denoiser's output is taken to be (:func:`prediction_target`)."""


def extract(arr: jax.Array, t: jax.Array, ndim: int) -> jax.Array:
    """Gather ``arr[t]`` and append singleton axes so it broadcasts against an ``ndim`` array.

    Args:
        arr: a ``[num_steps]`` schedule array.
        t: integer timesteps, scalar or of shape ``x.shape[:k]``.
        ndim: rank of the array the result multiplies.

    Returns:
        ``arr[t]`` reshaped to ``t.shape + (1,) * (ndim - t.ndim)``.
    """
    t = jnp.asarray(t)
    vals = arr[t]
    return vals.reshape(t.shape + (1,) * (ndim - t.ndim))


def q_sample(schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Sample the forward process in closed form, ``q(x_t | x_0)``.

    Implements ``x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε`` with ``ε = noise ~ N(0, I)`` (Ho et al. 2020,
    eq. 4; the paper's ``C^δ`` from the clean futures ``C^0``).

    Args:
        schedule: the noise schedule.
        x0: clean data ``x_0``.
        t: timesteps (scalar or over the leading axes of ``x0``).
        noise: ``ε``, same shape as ``x0``.

    Returns:
        ``x_t``, same shape as ``x0``.
    """
    a = extract(schedule.sqrt_alpha_bars, t, x0.ndim)
    s = extract(schedule.sqrt_one_minus_alpha_bars, t, x0.ndim)
    return a * x0 + s * noise


def predict_x0(schedule: Schedule, x_t: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
    """Invert ``q_sample`` for ``x_0`` given a noise estimate.

    Implements ``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂) / √ᾱ_t``.

    Args:
        schedule: the noise schedule.
        x_t: noisy data at step ``t``.
        t: timesteps (scalar or over the leading axes of ``x_t``).
        eps: the noise estimate ``ε̂ = ε_θ(x_t, t, ·)``.

    Returns:
        ``x̂_0``, same shape as ``x_t``.
    """
    a = extract(schedule.sqrt_alpha_bars, t, x_t.ndim)
    s = extract(schedule.sqrt_one_minus_alpha_bars, t, x_t.ndim)
    return (x_t - s * eps) / a


def _check_prediction(prediction: str) -> None:
    if prediction not in PREDICTIONS:
        raise ValueError(f"unknown prediction {prediction!r}; known: {list(PREDICTIONS)}")


def prediction_target(
    schedule: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array, prediction: str
) -> jax.Array:
    """The regression target of a denoiser that predicts ``prediction``.

    With ``x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε`` (:func:`q_sample`) the target is ``ε`` (``"eps"``,
    Ho et al. 2020), ``x_0`` (``"x0"``) or ``v = √ᾱ_t ε − √(1 − ᾱ_t) x_0`` (``"v"``, Salimans &
    Ho 2022, eq. 7 of "Progressive distillation").

    Args:
        schedule: the noise schedule.
        x0: clean data ``x_0``.
        t: timesteps (scalar or over the leading axes of ``x0``).
        noise: ``ε``, same shape as ``x0``.
        prediction: one of :data:`PREDICTIONS`.

    Returns:
        The target, same shape as ``x0``.

    Raises:
        ValueError: on an unknown ``prediction``.
    """
    _check_prediction(prediction)
    if prediction == "eps":
        return noise
    if prediction == "x0":
        return x0
    a = extract(schedule.sqrt_alpha_bars, t, x0.ndim)
    s = extract(schedule.sqrt_one_minus_alpha_bars, t, x0.ndim)
    return a * noise - s * x0


def eps_from_prediction(
    schedule: Schedule, x_t: jax.Array, t: jax.Array, out: jax.Array, prediction: str
) -> jax.Array:
    """The noise estimate ``ε̂`` implied by a denoiser output of kind ``prediction``.

    ``"eps"``: ``ε̂ = out``. ``"x0"``: ``ε̂ = (x_t − √ᾱ_t x̂_0)/√(1 − ᾱ_t)``. ``"v"``:
    ``ε̂ = √(1 − ᾱ_t) x_t + √ᾱ_t v̂`` (from ``x_t`` and ``v`` being a rotation of ``(x_0, ε)``).
    Every ε-based sampler then runs unchanged; for ``"x0"`` its implied ``x̂_0`` is the
    network's own.

    Args:
        schedule: the noise schedule.
        x_t: noisy data at step ``t``.
        t: timesteps (scalar or over the leading axes of ``x_t``).
        out: the denoiser's output, same shape as ``x_t``.
        prediction: one of :data:`PREDICTIONS`.

    Returns:
        ``ε̂``, same shape as ``x_t``.

    Raises:
        ValueError: on an unknown ``prediction``.
    """
    _check_prediction(prediction)
    if prediction == "eps":
        return out
    a = extract(schedule.sqrt_alpha_bars, t, x_t.ndim)
    s = extract(schedule.sqrt_one_minus_alpha_bars, t, x_t.ndim)
    if prediction == "x0":
        return (x_t - a * out) / s
    return s * x_t + a * out


@dataclasses.dataclass(frozen=True)
class _AsEps:
    prediction: str

    def __call__(self, fn, schedule, x_t, t, context):
        return eps_from_prediction(schedule, x_t, t, fn(x_t, t, context), self.prediction)


def as_eps(fn: Callable, schedule: Schedule, prediction: str) -> Callable:
    """``fn`` (a denoiser predicting ``prediction``) as the ``eps_fn`` the samplers take.

    Args:
        fn: ``fn(x_t, t, context) -> out`` (a function or a PyTree such as
            ``jax.tree_util.Partial``).
        schedule: the schedule the sampler runs.
        prediction: one of :data:`PREDICTIONS`.

    Returns:
        ``fn`` itself for ``"eps"``; otherwise a ``jax.tree_util.Partial`` with the same call
        signature that returns :func:`eps_from_prediction` of ``fn``'s output (a PyTree, so
        the sampler's jit cache still hits across calls).

    Raises:
        ValueError: on an unknown ``prediction``.
    """
    _check_prediction(prediction)
    if prediction == "eps":
        return fn
    return jax.tree_util.Partial(_AsEps(prediction), fn, schedule)


@dataclasses.dataclass(frozen=True)
class _ClippedEps:
    bound: float

    def __call__(self, eps_fn, schedule, x_t, t, context):
        eps = eps_fn(x_t, t, context)
        a = extract(schedule.sqrt_alpha_bars, t, x_t.ndim)
        s = extract(schedule.sqrt_one_minus_alpha_bars, t, x_t.ndim)
        x0 = jnp.clip((x_t - s * eps) / a, -self.bound, self.bound)
        return (x_t - a * x0) / s


def clip_denoised(eps_fn: Callable, schedule: Schedule, bound: float) -> Callable:
    """``eps_fn`` whose implied ``x̂_0`` is clipped to ``[−bound, bound]`` (DDPM's clip_denoised).

    With ``x̂_0 = clip((x_t − √(1 − ᾱ_t) ε̂)/√ᾱ_t)`` the returned noise estimate is
    ``ε̃ = (x_t − √ᾱ_t x̂_0)/√(1 − ᾱ_t)``, so any ε-based sampler (DDPM, DDIM, a registered one)
    takes its step from the clipped ``x̂_0``. Where the clip does not bind, ``ε̃ = ε̂`` and the
    sampler stays exact. It tames schedules whose ``ᾱ`` at the noisiest step is tiny (cosine:
    ``1/√ᾱ_Γ`` amplifies every error of ``ε̂`` there by ~10²).

    Args:
        eps_fn: ``eps_fn(x_t, t, context) -> ε̂`` (a function or a PyTree such as
            ``jax.tree_util.Partial``).
        schedule: the schedule the sampler runs.
        bound: the clip, in the units of ``x_0``.

    Returns:
        A ``jax.tree_util.Partial`` with the same call signature (a PyTree, so the sampler's
        jit cache still hits across calls).
    """
    return jax.tree_util.Partial(_ClippedEps(float(bound)), eps_fn, schedule)


def posterior(
    schedule: Schedule, x0: jax.Array, x_t: jax.Array, t: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Mean and variance of the forward posterior ``q(x_{t−1} | x_t, x_0)``.

    Implements (Ho et al. 2020, eqs. 6–7)::

        μ̃_t = β_t √ᾱ_{t−1} / (1 − ᾱ_t) · x_0 + √α_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t) · x_t
        β̃_t = β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t)

    At ``t = 0`` (``ᾱ_{−1} = 1``) the mean is ``x_0`` and the variance 0.

    Args:
        schedule: the noise schedule.
        x0: clean data (or an estimate ``x̂_0``).
        x_t: noisy data at step ``t``.
        t: timesteps (scalar or over the leading axes).

    Returns:
        ``(mean, variance, log_variance_clipped)``; the variances have shape
        ``t.shape + (1,) * (x_t.ndim − t.ndim)`` and broadcast against ``mean``.
    """
    nd = x_t.ndim
    mean = (
        extract(schedule.posterior_mean_coef1, t, nd) * x0
        + extract(schedule.posterior_mean_coef2, t, nd) * x_t
    )
    var = extract(schedule.posterior_variance, t, nd)
    log_var = extract(schedule.posterior_log_variance_clipped, t, nd)
    return mean, var, log_var


def denoising_loss(
    fn: Callable[[jax.Array, jax.Array, Any], jax.Array],
    schedule: Schedule,
    x0: jax.Array,
    key: jax.Array,
    *,
    prediction: str = "eps",
    context: Any = None,
    mask: jax.Array | None = None,
) -> jax.Array:
    """The simple denoising loss (Ho et al. 2020, eq. 14) for an ε-, x₀- or v-predictor, masked.

    Implements ``L = E_{t ~ U{0..Γ−1}, ε ~ N(0, I)} ‖y − f_θ(√ᾱ_t x_0 + √(1−ᾱ_t) ε, t, c)‖²``
    with ``y`` the :func:`prediction_target` (``ε`` for ``"eps"``: DDPM's ε-loss), as the mean
    over valid elements: ``Σ m ⊙ (y − ŷ)² / Σ m`` with ``m`` the mask broadcast to
    ``x0.shape``. One ``t`` is drawn per example along the leading axis of ``x0``. The three
    targets weight the steps differently. Measured in ``x_0``'s error (``x_t`` fixed,
    ``Δε = −√SNR_t Δx_0``, ``SNR_t = ᾱ_t/(1 − ᾱ_t)``) the ε-loss weights step ``t`` by
    ``SNR_t``, the x₀-loss by 1 and the v-loss by ``1 + SNR_t``; so relative to the ε-loss the
    x₀-loss weights it by ``1/SNR_t`` (towards the noisy end) and the v-loss by
    ``1 + 1/SNR_t``.

    Args:
        fn: ``fn(x_t, t, context) -> ŷ``, called once with ``x_t`` of ``x0``'s shape and ``t``
            of shape ``[x0.shape[0]]`` (int32).
        schedule: the noise schedule.
        x0: clean data, leading axis the batch (e.g. ``[B, F, 2]`` futures).
        key: a PRNG key; split into one key for ``t`` and one for ``ε``.
        prediction: one of :data:`PREDICTIONS`, what ``fn`` predicts.
        context: passed to ``fn`` unchanged.
        mask: optional validity mask broadcastable to ``x0`` when aligned on the leading axes
            (e.g. ``[B]`` agents or ``[B, F]`` future steps); 1/True where the target is real.

    Returns:
        The scalar loss (0 when the mask is all false).

    Raises:
        ValueError: on an unknown ``prediction`` (from :func:`prediction_target`).
    """
    key_t, key_eps = jax.random.split(key)
    t = jax.random.randint(key_t, (x0.shape[0],), 0, schedule.num_steps, dtype=jnp.int32)
    noise = jax.random.normal(key_eps, x0.shape, x0.dtype)
    x_t = q_sample(schedule, x0, t, noise)
    target = prediction_target(schedule, x0, t, noise, prediction)
    err = jnp.square(target - fn(x_t, t, context))
    if mask is None:
        return jnp.mean(err)
    m = jnp.asarray(mask, dtype=err.dtype)
    m = jnp.broadcast_to(m.reshape(m.shape + (1,) * (err.ndim - m.ndim)), err.shape)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)


def eps_loss(
    eps_fn: Callable[[jax.Array, jax.Array, Any], jax.Array],
    schedule: Schedule,
    x0: jax.Array,
    key: jax.Array,
    *,
    context: Any = None,
    mask: jax.Array | None = None,
) -> jax.Array:
    """The simple ε-prediction loss of DDPM (Ho et al. 2020, eq. 14), masked.

    Implements ``L = E_{t ~ U{0..Γ−1}, ε ~ N(0, I)} ‖ε − ε_θ(√ᾱ_t x_0 + √(1−ᾱ_t) ε, t, c)‖²``:
    :func:`denoising_loss` with ``prediction="eps"`` (the same draws of ``t`` and ``ε``).

    Args:
        eps_fn: ``eps_fn(x_t, t, context) -> ε̂``, called once with ``x_t`` of ``x0``'s shape and
            ``t`` of shape ``[x0.shape[0]]`` (int32).
        schedule: the noise schedule.
        x0: clean data, leading axis the batch (e.g. ``[B, F, 2]`` futures).
        key: a PRNG key; split into one key for ``t`` and one for ``ε``.
        context: passed to ``eps_fn`` unchanged.
        mask: optional validity mask broadcastable to ``x0`` when aligned on the leading axes
            (e.g. ``[B]`` agents or ``[B, F]`` future steps); 1/True where the target is real.

    Returns:
        The scalar loss (0 when the mask is all false).
    """
    return denoising_loss(eps_fn, schedule, x0, key, prediction="eps", context=context, mask=mask)
