"""Physics baselines on the same samples and evaluator as the model: constant velocity (CV)
and constant acceleration (CA), extrapolated from the end of the history."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cdstraj_jax.models import geometry

BASELINES = ("cv", "ca")


def constant_velocity(hist, fut_len: int, mask=None) -> np.ndarray:
    """``p(t0 + k dt) = p(t0) + k (p(t0) − p(t0 − dt))``: the last history step's velocity.

    The model's own constant-velocity base (:func:`cdstraj_jax.models.geometry.constant_velocity`)
    with a look-back of one frame, so the baseline and the base it improves on are one function.

    Args:
        hist: ``[batch, H, 2]`` agent-frame history, metres, oldest first.
        fut_len: future frames F.
        mask: ``[batch, H]`` bool, the valid history frames (default: all).

    Returns:
        ``[batch, F, 2]`` predicted positions, metres.
    """
    hist = jnp.asarray(hist, jnp.float32)
    mask = jnp.ones(hist.shape[:-1], bool) if mask is None else jnp.asarray(mask, bool)
    return np.asarray(geometry.constant_velocity(hist, mask, fut_len, 1), np.float32)


def constant_acceleration(hist, fut_len: int, dt: float) -> np.ndarray:
    """``p(t0 + τ) = p(t0) + τ v + τ² a / 2`` with ``v``, ``a`` from the last three points
    (backward differences at ``t0``: ``v = (3p₀ − 4p₋₁ + p₋₂) / 2dt``, ``a = (p₀ − 2p₋₁ + p₋₂)
    / dt²``).

    Args:
        hist: ``[batch, H, 2]`` agent-frame history, metres, oldest first.
        fut_len: future frames F.
        dt: sample period, seconds (0.2 at 5 Hz).

    Returns:
        ``[batch, F, 2]`` predicted positions, metres.
    """
    hist = np.asarray(hist, np.float64)
    p0, p1, p2 = hist[:, -1], hist[:, -2], hist[:, -3]
    v = (3 * p0 - 4 * p1 + p2) / (2 * dt)
    a = (p0 - 2 * p1 + p2) / dt**2
    tau = dt * np.arange(1, fut_len + 1)
    pred = (
        p0[:, None] + tau[None, :, None] * v[:, None] + 0.5 * tau[None, :, None] ** 2 * a[:, None]
    )
    return pred.astype(np.float32)


def baseline_predict(name: str, hist, fut_len: int, dt: float) -> np.ndarray:
    """Dispatches ``"cv"`` / ``"ca"``."""
    if name == "cv":
        return constant_velocity(hist, fut_len)
    if name == "ca":
        return constant_acceleration(hist, fut_len, dt)
    raise ValueError(f"unknown baseline '{name}' (known: {BASELINES})")
