"""Noise schedules for the characterized diffusion: a :class:`Schedule` PyTree and its factory.

Timestep convention
-------------------
The paper indexes diffusion steps by ``δ ∈ {1, …, Γ}``; this package indexes them by an integer
``t = δ − 1 ∈ {0, …, num_steps − 1}`` that is used directly as an array index, so
``schedule.betas[t]`` is the paper's ``β_δ`` and ``schedule.alpha_bars[t]`` is
``ᾱ_δ = ∏_{s ≤ δ} α_s``. ``t = num_steps − 1`` is the noisiest step (the paper's ``δ = Γ``,
where ``Ĉ^Γ ~ N(0, I)``) and ``t = 0`` the last reverse step, whose output is the sample.

Every array of a :class:`Schedule` is derived from ``betas`` alone (:func:`schedule_from_betas`),
so a custom schedule, or one whose betas are traced (e.g. learned or swept under ``vmap``), gets
the same derived quantities as the built-in kinds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "BETA_SCHEDULES",
    "Schedule",
    "cosine_betas",
    "linear_betas",
    "make_schedule",
    "quadratic_betas",
    "register_beta_schedule",
    "schedule_from_betas",
    "sigmoid_betas",
]

_DATA_FIELDS = (
    "betas",
    "alphas",
    "alpha_bars",
    "log_alpha_bars",
    "alpha_bars_prev",
    "sqrt_alpha_bars",
    "sqrt_one_minus_alpha_bars",
    "posterior_variance",
    "posterior_log_variance_clipped",
    "posterior_mean_coef1",
    "posterior_mean_coef2",
)


@dataclasses.dataclass(frozen=True)
class Schedule:
    """Precomputed arrays of a discrete DDPM noise schedule (a PyTree; ``num_steps`` is static).

    All arrays have shape ``[num_steps]`` and are indexed by ``t ∈ {0, …, num_steps − 1}``
    (paper step ``δ = t + 1``).

    Attributes:
        betas: ``β_t``, the forward noise variance of step ``t``.
        alphas: ``α_t = 1 − β_t``.
        alpha_bars: ``ᾱ_t = ∏_{s=0}^{t} α_s``, so ``q(x_t | x_0) = N(√ᾱ_t x_0, (1 − ᾱ_t) I)``.
            Every other array is derived from :attr:`log_alpha_bars`, its one source.
        log_alpha_bars: ``log ᾱ_t = Σ_{s≤t} log(1 − β_s)``, which the samplers read (so that
            ``1 − ᾱ_t/ᾱ_p = −expm1(log ᾱ_t − log ᾱ_p)`` keeps full accuracy).
        alpha_bars_prev: ``ᾱ_{t−1}``, with ``ᾱ_{−1} = 1`` (the clean data).
        sqrt_alpha_bars: ``√ᾱ_t``.
        sqrt_one_minus_alpha_bars: ``√(1 − ᾱ_t)``.
        posterior_variance: ``β̃_t = β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t)``, the variance of
            ``q(x_{t−1} | x_t, x_0)``; it is exactly 0 at ``t = 0``.
        posterior_log_variance_clipped: ``log β̃_t`` with ``β̃_0`` replaced by ``β̃_1`` (finite).
        posterior_mean_coef1: ``β_t √ᾱ_{t−1} / (1 − ᾱ_t)``, the weight of ``x_0`` in the
            posterior mean.
        posterior_mean_coef2: ``√α_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t)``, the weight of ``x_t``.
        num_steps: ``Γ``, the number of diffusion steps (static PyTree metadata).
    """

    betas: jax.Array
    alphas: jax.Array
    alpha_bars: jax.Array
    log_alpha_bars: jax.Array
    alpha_bars_prev: jax.Array
    sqrt_alpha_bars: jax.Array
    sqrt_one_minus_alpha_bars: jax.Array
    posterior_variance: jax.Array
    posterior_log_variance_clipped: jax.Array
    posterior_mean_coef1: jax.Array
    posterior_mean_coef2: jax.Array
    num_steps: int = dataclasses.field(metadata={"static": True})


jax.tree_util.register_dataclass(
    Schedule, data_fields=list(_DATA_FIELDS), meta_fields=["num_steps"]
)


# --------------------------------------------------------------------------------------------
# Beta schedules: pure functions (num_steps, **kw) -> float64 numpy array of shape [num_steps].
# --------------------------------------------------------------------------------------------


def linear_betas(num_steps: int, beta_start: float = 1e-4, beta_end: float = 5e-2) -> np.ndarray:
    """Linear betas, ``β_t = β_start + (β_end − β_start) t / (Γ − 1)``.

    The defaults (1e-4 → 5e-2) are the schedule of MID and LED (and of CDSTraj) over 100 steps.
    """
    return np.linspace(beta_start, beta_end, num_steps, dtype=np.float64)


def quadratic_betas(num_steps: int, beta_start: float = 1e-4, beta_end: float = 5e-2) -> np.ndarray:
    """Quadratic betas, ``β_t = (√β_start + (√β_end − √β_start) t / (Γ − 1))²`` (LED's "quad")."""
    return np.linspace(math.sqrt(beta_start), math.sqrt(beta_end), num_steps) ** 2


def sigmoid_betas(
    num_steps: int,
    beta_start: float = 1e-4,
    beta_end: float = 5e-2,
    *,
    low: float = -6.0,
    high: float = 6.0,
) -> np.ndarray:
    """Sigmoid betas, ``β_t = β_start + (β_end − β_start) σ(u_t)``, ``u_t`` linear in [low, high].

    This is the "sigmoid" schedule of MID/LED (``u`` from −6 to 6).
    """
    u = np.linspace(low, high, num_steps, dtype=np.float64)
    return beta_start + (beta_end - beta_start) / (1.0 + np.exp(-u))


def cosine_betas(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """Cosine schedule of Nichol & Dhariwal (2021), eq. 17.

    ``ᾱ(τ) = f(τ) / f(0)`` with ``f(τ) = cos²(((τ/Γ + s) / (1 + s)) · π/2)``, and
    ``β_t = min(1 − ᾱ(t+1) / ᾱ(t), max_beta)`` for ``t = 0, …, Γ − 1``.
    """
    tau = np.arange(num_steps + 1, dtype=np.float64) / num_steps
    f = np.cos((tau + s) / (1.0 + s) * math.pi / 2.0) ** 2
    alpha_bar = f / f[0]
    return np.minimum(1.0 - alpha_bar[1:] / alpha_bar[:-1], max_beta)


BETA_SCHEDULES: dict[str, Callable[..., np.ndarray]] = {
    "linear": linear_betas,
    "cosine": cosine_betas,
    "quadratic": quadratic_betas,
    "sigmoid": sigmoid_betas,
}
"""Registry of named beta schedules used by :func:`make_schedule`; see
:func:`register_beta_schedule`."""


def register_beta_schedule(name: str, fn: Callable[..., Any], *, overwrite: bool = False) -> None:
    """Register ``fn(num_steps, **kw) -> betas`` under ``name`` for :func:`make_schedule`.

    Args:
        name: the ``kind`` string that selects it.
        fn: a pure function returning ``num_steps`` betas in (0, 1).
        overwrite: allow replacing an existing entry.

    Raises:
        ValueError: if ``name`` is taken and ``overwrite`` is false.
    """
    if name in BETA_SCHEDULES and not overwrite:
        raise ValueError(f"beta schedule {name!r} is already registered")
    BETA_SCHEDULES[name] = fn


# --------------------------------------------------------------------------------------------
# Schedule construction.
# --------------------------------------------------------------------------------------------


def _derive(betas, xp, dtype) -> dict[str, Any]:
    """All Schedule arrays from ``betas`` with array namespace ``xp`` (numpy or jax.numpy)."""
    alphas = 1.0 - betas
    log_alpha_bars = xp.cumsum(xp.log1p(-betas))  # the one source of ᾱ
    alpha_bars = xp.exp(log_alpha_bars)
    alpha_bars_prev = xp.concatenate([xp.ones((1,), dtype=alpha_bars.dtype), alpha_bars[:-1]])
    one_minus = 1.0 - alpha_bars
    post_var = betas * (1.0 - alpha_bars_prev) / one_minus
    # β̃_0 is exactly 0; the clipped log uses β̃_1 there (as in Ho et al.'s reference code).
    clip_src = post_var[1:2] if post_var.shape[0] > 1 else betas[:1]
    post_log_var = xp.log(xp.concatenate([clip_src, post_var[1:]]))
    out = {
        "betas": betas,
        "alphas": alphas,
        "alpha_bars": alpha_bars,
        "log_alpha_bars": log_alpha_bars,
        "alpha_bars_prev": alpha_bars_prev,
        "sqrt_alpha_bars": xp.sqrt(alpha_bars),
        "sqrt_one_minus_alpha_bars": xp.sqrt(one_minus),
        "posterior_variance": post_var,
        "posterior_log_variance_clipped": post_log_var,
        "posterior_mean_coef1": betas * xp.sqrt(alpha_bars_prev) / one_minus,
        "posterior_mean_coef2": xp.sqrt(alphas) * (1.0 - alpha_bars_prev) / one_minus,
    }
    return {k: jnp.asarray(v, dtype=dtype) for k, v in out.items()}


def schedule_from_betas(betas, *, dtype=jnp.float32) -> Schedule:
    """Build a :class:`Schedule` from a 1-D array of betas.

    Concrete betas are processed in float64 NumPy and cast to ``dtype`` at the end (so
    ``ᾱ_t = ∏ α_s`` is accurate to the last bit of ``dtype``); traced betas (under ``jit``,
    ``grad`` or ``vmap``) go through ``jax.numpy`` so the schedule stays differentiable.

    Args:
        betas: ``[Γ]`` values in (0, 1].
        dtype: dtype of the stored arrays.

    Returns:
        The schedule with ``num_steps = Γ``.

    Raises:
        ValueError: if concrete betas are not 1-D, empty, non-finite or outside (0, 1].
    """
    try:
        b = np.asarray(betas, dtype=np.float64)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        b = None
    if b is None:  # traced
        b = jnp.asarray(betas)
        if b.ndim != 1 or b.shape[0] < 1:
            raise ValueError(f"betas must be a non-empty 1-D array, got shape {b.shape}")
        return Schedule(**_derive(b, jnp, dtype), num_steps=int(b.shape[0]))
    if b.ndim != 1 or b.shape[0] < 1:
        raise ValueError(f"betas must be a non-empty 1-D array, got shape {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b <= 0.0) or np.any(b > 1.0):
        bad = b[~(np.isfinite(b) & (b > 0.0) & (b <= 1.0))][0]
        raise ValueError(f"betas must lie in (0, 1], got {bad!r}")
    return Schedule(**_derive(b, np, dtype), num_steps=int(b.shape[0]))


def make_schedule(
    kind: str = "linear",
    num_steps: int | None = None,
    *,
    betas=None,
    dtype=jnp.float32,
    **kw: Any,
) -> Schedule:
    """Pure factory for a :class:`Schedule`.

    Args:
        kind: ``"linear"`` (β 1e-4 → 5e-2, MID/LED), ``"cosine"`` (Nichol & Dhariwal),
            ``"quadratic"``, ``"sigmoid"``, any name added with :func:`register_beta_schedule`,
            or ``"custom"`` together with ``betas``.
        num_steps: ``Γ``; defaults to 100, or to ``len(betas)`` for a custom schedule.
        betas: a custom ``[Γ]`` beta array (then ``kind`` must be ``"custom"`` or left at its
            default).
        dtype: dtype of the stored arrays.
        **kw: parameters of the beta schedule, e.g. ``beta_start``/``beta_end`` for linear,
            quadratic and sigmoid, ``s``/``max_beta`` for cosine.

    Returns:
        The schedule.

    Raises:
        ValueError: on an unknown kind, bad parameters or inconsistent ``num_steps``.
    """
    if not isinstance(kind, str):
        # e.g. a whole config passed for its diffusion.schedule: name the type, not its repr
        raise TypeError(f"schedule kind must be a name (str), got {type(kind).__name__}")
    if betas is not None:
        if kind not in ("custom", "linear"):
            raise ValueError(f"betas= given with kind={kind!r}; use kind='custom'")
        if kw:
            raise ValueError(f"betas= takes no schedule parameters, got {sorted(kw)}")
        sched = schedule_from_betas(betas, dtype=dtype)
        if num_steps is not None and num_steps != sched.num_steps:
            raise ValueError(f"num_steps={num_steps} but betas has {sched.num_steps} entries")
        return sched
    if kind == "custom":
        raise ValueError("kind='custom' needs betas=")
    if kind not in BETA_SCHEDULES:
        raise ValueError(
            f"unknown schedule kind {kind!r}; known: {sorted(BETA_SCHEDULES)} or 'custom'"
        )
    n = 100 if num_steps is None else num_steps
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    try:
        b = BETA_SCHEDULES[kind](int(n), **kw)
    except TypeError as e:
        raise ValueError(f"bad parameters for schedule {kind!r}: {e}") from None
    return schedule_from_betas(b, dtype=dtype)
