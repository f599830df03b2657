"""Samples of the target's future from the predicted maneuver mixture.

The decoder predicts, for each of the ``M`` maneuver modes, a probability ``P(m)`` and at
every future frame ``f`` a bivariate Gaussian ``N(μ_{m,f}, Σ_{m,f})`` with
``Σ = [[σx², ρ σx σy], [ρ σx σy, σy²]]`` (the paper's NLL, eq. of the maneuver-based decoder).
The frames are independent given the mode, as the NLL treats them, so a sample is a mode drawn
by its probability and then one independent draw per frame: its path is as rough as the model's
per-frame uncertainty says, not a smooth trajectory.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from cdstraj_jax.models.cdstraj import Outputs


def _sample_one(key, log_probs, mu, sigma, rho, num_samples: int):
    """K futures of one example: ``log_probs [M]``, ``mu, sigma [M, F, 2]``, ``rho [M, F]``
    → ``[K, F, 2]`` metres, and the drawn modes ``[K]``."""
    key_mode, key_xy = jax.random.split(key)
    modes = jax.random.categorical(key_mode, log_probs, shape=(num_samples,))
    z = jax.random.normal(key_xy, (num_samples, mu.shape[1], 2), mu.dtype)
    m, s, r = mu[modes], sigma[modes], rho[modes]
    # x = μ + L z with L the Cholesky factor of Σ
    dx = s[..., 0] * z[..., 0]
    dy = s[..., 1] * (r * z[..., 0] + jnp.sqrt(jnp.maximum(1.0 - r**2, 0.0)) * z[..., 1])
    return m + jnp.stack([dx, dy], -1), modes


@functools.partial(jax.jit, static_argnames="num_samples")
def sample_trajectories(
    outputs: Outputs, key: jax.Array, num_samples: int
) -> tuple[jax.Array, jax.Array]:
    """``K`` futures of each target, drawn from its predicted maneuver mixture.

    Args:
        outputs: the network's outputs for a batch (:func:`cdstraj_jax.models.predict`), or
            an ensemble's pooled mixture.
        key: a PRNG key; example ``b`` draws from ``fold_in(key, b)``, so a batch's samples do
            not depend on the batch size.
        num_samples: ``K``, futures per target (static).

    Returns:
        ``(futures, modes)``: ``[B, K, F, 2]`` metres in the target's agent frame, and ``[B, K]``
        the mode each was drawn from.
    """
    b = outputs.mu.shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(b))
    return jax.vmap(_sample_one, in_axes=(0, 0, 0, 0, 0, None))(
        keys, outputs.mode_log_probs, outputs.mu, outputs.sigma, outputs.rho, num_samples
    )
