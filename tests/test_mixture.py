"""K futures of the target from the predicted maneuver mixture."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cdstraj_jax.models.cdstraj import Outputs
from cdstraj_jax.models.mixture import sample_trajectories


def outputs(batch=2, frames=3):
    """Two modes per example: P = 0.25 / 0.75, distinct means, correlated Gaussians."""
    mu = np.zeros((batch, 2, frames, 2), np.float32)
    mu[:, 1] = [10.0, -2.0]
    sigma = np.broadcast_to(np.array([0.5, 2.0], np.float32), (batch, 2, frames, 2)).copy()
    rho = np.full((batch, 2, frames), 0.6, np.float32)
    log_p = np.log(np.broadcast_to(np.array([0.25, 0.75], np.float32), (batch, 2)))
    return Outputs(
        jnp.asarray(log_p), None, None, jnp.asarray(mu), jnp.asarray(sigma), jnp.asarray(rho)
    )


def test_samples_follow_the_mixture():
    k = 20000
    futures, modes = sample_trajectories(outputs(), jax.random.key(0), k)
    chex.assert_shape(futures, (2, k, 3, 2))
    chex.assert_shape(modes, (2, k))
    futures, modes = np.asarray(futures), np.asarray(modes)
    np.testing.assert_allclose((modes == 1).mean(1), 0.75, atol=0.015)
    for m, mean in ((0, [0.0, 0.0]), (1, [10.0, -2.0])):
        xy = futures[0][modes[0] == m].reshape(-1, 2)
        np.testing.assert_allclose(xy.mean(0), mean, atol=0.05)
        cov = np.cov(xy.T)
        np.testing.assert_allclose(np.sqrt(np.diag(cov)), [0.5, 2.0], rtol=0.03)
        np.testing.assert_allclose(cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1]), 0.6, atol=0.02)


def test_an_example_draws_the_same_futures_in_any_batch():
    key = jax.random.key(3)
    big, _ = sample_trajectories(outputs(batch=3), key, 5)
    small, _ = sample_trajectories(outputs(batch=2), key, 5)
    chex.assert_trees_all_close(big[:2], small, atol=0.0)
    assert not np.allclose(big[0], big[1])  # each example its own stream
