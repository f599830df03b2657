"""Samplers as values: frozen PyTrees that say how the reverse diffusion steps.

A sampler is built once, at the top (from a config or the command line), and passed unchanged
to :func:`cdstraj_jax.diffusion.sample`. Its *structural* fields (how many steps, their
spacing, the DDPM variance, whether noise is drawn) are static PyTree metadata: another value
compiles another program. Its *numeric* fields (DDIM's η) are PyTree leaves, traced under
``jit``: a sweep over η compiles once and can be ``vmap``-ped::

    jax.vmap(lambda eta: diffusion.sample(eps_fn, sched, key, shape, num_samples=20,
                                          sampler=diffusion.DDIM(steps=10, eta=eta)))(etas)

The protocol a sampler follows (a user's own sampler is a small frozen class with these four
members, registered as a PyTree, or a hashable object with no array fields at all):

* ``stochastic: bool`` — whether :meth:`update` takes noise (static; no noise is drawn when
  false);
* ``timesteps(num_steps) -> (timesteps, prev)`` — the visited steps, static NumPy ``int32``
  arrays (descending; ``prev = −1`` marks the final step, where ``ᾱ_{−1} = 1``);
* ``coefficients(schedule, timesteps, prev) -> coeffs`` — a PyTree of ``[S]`` arrays, one
  slice per visited step, computed once outside the scan;
* ``update(x_t, eps, coeffs_i, noise_i) -> x_prev`` — pure, elementwise-broadcastable.

Both built-in samplers are affine, ``x_prev = a·x_t + b·ε̂ + c·z``. Every ``ᾱ`` they use is
``schedule.log_alpha_bars``, the schedule's one source of it.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from cdstraj_jax.diffusion.schedules import Schedule

__all__ = [
    "DDIM",
    "DDPM",
    "SAMPLER_NAMES",
    "Sampler",
    "TIMESTEP_SPACINGS",
    "affine_update",
    "inference_timesteps",
    "sampler_from_name",
]

TIMESTEP_SPACINGS = ("trailing", "leading", "linspace")
"""The ``spacing`` values of :func:`inference_timesteps`."""


class Sampler(Protocol):
    """What :func:`cdstraj_jax.diffusion.sample` needs of a sampler (see the module docstring)."""

    stochastic: bool

    def timesteps(self, num_steps: int) -> tuple[np.ndarray, np.ndarray]: ...

    def coefficients(self, schedule: Schedule, timesteps: np.ndarray, prev: np.ndarray) -> Any: ...

    def update(self, x_t: jax.Array, eps: jax.Array, coeffs: Any, noise: Any) -> jax.Array: ...


# --------------------------------------------------------------------------------------------
# Timesteps.
# --------------------------------------------------------------------------------------------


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
        ValueError: on ``S`` outside ``[1, Γ]`` or an unknown spacing.
    """
    n = num_steps
    s = n if num_inference_steps is None else num_inference_steps
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 1 <= s <= n:
        raise ValueError(
            f"num_inference_steps must be an int in [1, {n}], got {num_inference_steps!r}"
        )
    i = np.arange(s)
    if spacing == "trailing":
        t = np.floor(n - i * (n / s) + 0.5).astype(np.int64) - 1
    elif spacing == "leading":
        t = (s - 1 - i) * (n // s)
    elif spacing == "linspace":
        t = np.floor(np.linspace(n - 1, 0, s) + 0.5).astype(np.int64)
    else:
        raise ValueError(f"unknown timestep spacing {spacing!r}; known: {TIMESTEP_SPACINGS}")
    assert np.all(np.diff(t) < 0) and t[0] <= n - 1 and t[-1] >= 0, t
    prev = np.concatenate([t[1:], [-1]])
    return t.astype(np.int32), prev.astype(np.int32)


def _check_steps(steps, spacing: str) -> None:
    if steps is not None and (
        isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1
    ):
        raise ValueError(f"steps must be a positive int or None (every step), got {steps!r}")
    if spacing not in TIMESTEP_SPACINGS:
        raise ValueError(f"unknown timestep spacing {spacing!r}; known: {TIMESTEP_SPACINGS}")


# --------------------------------------------------------------------------------------------
# The affine family.
# --------------------------------------------------------------------------------------------


def affine_update(x_t: jax.Array, eps: jax.Array, c: dict, noise: jax.Array | None) -> jax.Array:
    """``x_prev = a·x_t + b·ε̂ (+ c·z)``, the update of every built-in sampler."""
    out = c["a"] * x_t + c["b"] * eps
    if noise is not None:
        out = out + c["c"] * noise
    return out


def _gather(schedule: Schedule, timesteps: np.ndarray, prev: np.ndarray):
    """``log ᾱ_t``, ``log ᾱ_prev`` and the final-step mask for the visited steps.

    ``1 − ᾱ`` is formed as ``−expm1(log ᾱ)``, so that ``1 − ᾱ_t ≈ β_0`` near ``t = 0`` and
    ``1 − ᾱ_t/ᾱ_prev`` keep full float32 accuracy.
    """
    log_ab = schedule.log_alpha_bars
    has_prev = jnp.asarray(prev >= 0)
    log_ab_t = log_ab[jnp.asarray(timesteps)]
    log_ab_p = jnp.where(has_prev, log_ab[jnp.asarray(np.maximum(prev, 0))], 0.0)
    return log_ab_t, log_ab_p, has_prev


@dataclasses.dataclass(frozen=True)
class DDPM:
    """Ancestral DDPM sampling (Ho et al. 2020, Alg. 2), respaced when ``steps < Γ``.

    For a visited step ``t`` with predecessor ``p`` (``p = t − 1`` without striding) let
    ``ᾱ'_t = ᾱ_t/ᾱ_p``, ``β'_t = 1 − ᾱ'_t`` (Nichol & Dhariwal's respacing; ``= α_t, β_t`` when
    ``p = t − 1``). The step is::

        x_p = (x_t − β'_t / √(1 − ᾱ_t) · ε̂) / √ᾱ'_t + σ_t z,   z ~ N(0, I)

    with ``σ²_t = β'_t (1 − ᾱ_p)/(1 − ᾱ_t)`` (``variance="posterior"``, the variance of
    ``q(x_p | x_t, x_0)``) or ``σ²_t = β'_t`` (``variance="beta"``: the paper's
    ``√(1 − α_δ) z``). No noise is added at the final step.

    Every field is structural (static): a DDPM sampler has no numeric option.

    Attributes:
        steps: visited steps ``S``; ``None`` for every one of the schedule's ``Γ``.
        spacing: a :data:`TIMESTEP_SPACINGS` entry (matters only when ``S < Γ``).
        variance: ``"posterior"`` or ``"beta"``.
    """

    steps: int | None = None
    spacing: str = "trailing"
    variance: str = "posterior"

    stochastic = True

    def __post_init__(self):
        _check_steps(self.steps, self.spacing)
        if self.variance not in ("posterior", "beta"):
            raise ValueError(f"DDPM variance must be 'posterior' or 'beta', got {self.variance!r}")

    def timesteps(self, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
        return inference_timesteps(num_steps, self.steps, self.spacing)

    def coefficients(self, schedule: Schedule, timesteps: np.ndarray, prev: np.ndarray) -> dict:
        log_ab_t, log_ab_p, has_prev = _gather(schedule, timesteps, prev)
        log_alpha = log_ab_t - log_ab_p  # log ᾱ'_t
        beta = -jnp.expm1(log_alpha)  # β'_t
        one_minus_ab_t = -jnp.expm1(log_ab_t)
        var = (
            beta * (-jnp.expm1(log_ab_p)) / one_minus_ab_t if self.variance == "posterior" else beta
        )
        return {
            "a": jnp.exp(-0.5 * log_alpha),
            "b": -beta * jnp.exp(-0.5 * log_alpha) / jnp.sqrt(one_minus_ab_t),
            "c": jnp.where(has_prev, jnp.sqrt(var), 0.0),
        }

    update = staticmethod(affine_update)


jax.tree_util.register_dataclass(DDPM, data_fields=[], meta_fields=["steps", "spacing", "variance"])


@jax.tree_util.register_pytree_node_class
class DDIM:
    """DDIM sampling (Song et al. 2021, eq. 12) over ``steps`` visited steps.

    With ``x̂_0 = (x_t − √(1 − ᾱ_t) ε̂)/√ᾱ_t`` and
    ``σ_t = η √((1 − ᾱ_p)/(1 − ᾱ_t)) √(1 − ᾱ_t/ᾱ_p)``::

        x_p = √ᾱ_p x̂_0 + √(1 − ᾱ_p − σ_t²) ε̂ + σ_t z

    ``η = 0`` is the deterministic DDIM; ``η = 1`` with every step visited is exactly the DDPM
    posterior-variance step. At the final step (``ᾱ_p = 1``) the result is ``x̂_0``. Written as
    ``a·x_t + b·ε̂ + c·z`` with ``a = √(ᾱ_p/ᾱ_t)``,
    ``b = √(1 − ᾱ_p − σ²) − √(ᾱ_p/ᾱ_t) √(1 − ᾱ_t)``, ``c = σ``.

    ``eta`` is a PyTree leaf (traced under ``jit``/``vmap``); ``steps`` and ``spacing`` are
    static. Noise is drawn unless ``eta`` is a Python ``0`` (``stochastic``, static): an
    array ``eta`` always draws it, so a traced ``η = 0`` gives the deterministic result at the
    cost of the draws.

    Args:
        steps: visited steps ``S``; ``None`` for every one of the schedule's ``Γ``.
        eta: ``η ≥ 0``, a Python number or a JAX scalar.
        spacing: a :data:`TIMESTEP_SPACINGS` entry.

    Raises:
        ValueError: a bad ``steps`` or ``spacing``, or a Python ``eta`` that is negative or
            not finite.
    """

    def __init__(self, steps: int | None = 10, eta: float | jax.Array = 0.0, spacing="trailing"):
        _check_steps(steps, spacing)
        if isinstance(eta, numbers.Real):
            if not math.isfinite(eta) or eta < 0:
                raise ValueError(f"eta must be finite and >= 0, got {eta!r}")
            eta = float(eta)
        self.steps, self.eta, self.spacing = steps, eta, spacing
        self.stochastic = not (isinstance(eta, float) and eta == 0.0)

    def tree_flatten(self):
        return (self.eta,), (self.steps, self.spacing, self.stochastic)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        obj.steps, obj.spacing, obj.stochastic = aux
        (obj.eta,) = children
        return obj

    def __repr__(self) -> str:
        return f"DDIM(steps={self.steps!r}, eta={self.eta!r}, spacing={self.spacing!r})"

    def timesteps(self, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
        return inference_timesteps(num_steps, self.steps, self.spacing)

    def coefficients(self, schedule: Schedule, timesteps: np.ndarray, prev: np.ndarray) -> dict:
        log_ab_t, log_ab_p, has_prev = _gather(schedule, timesteps, prev)
        one_minus_ab_t = -jnp.expm1(log_ab_t)
        one_minus_ab_p = -jnp.expm1(log_ab_p)
        beta = -jnp.expm1(log_ab_t - log_ab_p)  # 1 − ᾱ_t/ᾱ_p
        eta = jnp.asarray(self.eta, dtype=log_ab_t.dtype)
        var = jnp.where(has_prev, eta**2 * one_minus_ab_p / one_minus_ab_t * beta, 0.0)
        ratio = jnp.exp(0.5 * (log_ab_p - log_ab_t))  # √(ᾱ_p/ᾱ_t)
        return {
            "a": ratio,
            "b": jnp.sqrt(jnp.maximum(one_minus_ab_p - var, 0.0))
            - ratio * jnp.sqrt(one_minus_ab_t),
            "c": jnp.sqrt(var),
        }

    update = staticmethod(affine_update)


SAMPLER_NAMES = ("ddpm", "ddpm_beta", "ddim")
"""The names :func:`sampler_from_name` knows."""


def sampler_from_name(
    name: str, *, steps: int | None = None, eta: float = 0.0, spacing: str = "trailing"
):
    """A built-in sampler by name, a thin convenience over the classes.

    Args:
        name: ``"ddpm"`` (posterior variance), ``"ddpm_beta"`` (σ² = β) or ``"ddim"``.
        steps: visited steps; ``None`` for every step.
        eta: DDIM's η (must be 0 for the DDPM samplers).
        spacing: a :data:`TIMESTEP_SPACINGS` entry.

    Raises:
        ValueError: an unknown name, η given to DDPM, or a bad option.
    """
    if name == "ddim":
        return DDIM(steps=steps, eta=eta, spacing=spacing)
    if name in ("ddpm", "ddpm_beta"):
        if not isinstance(eta, numbers.Real) or eta != 0.0:
            raise ValueError(f"eta={eta} is a DDIM parameter; DDPM takes none")
        return DDPM(
            steps=steps, spacing=spacing, variance="beta" if name == "ddpm_beta" else "posterior"
        )
    raise ValueError(f"unknown sampler {name!r}; known: {', '.join(SAMPLER_NAMES)}")
