"""Only the present agents are encoded and diffused: the same numbers as every padded slot.

``geometry.present_units`` (the K units of the present neighbours, chunk by chunk in a
``while`` loop) and ``encoders.present_rows`` (the encoder LSTM on the present agents' chunks,
a ``scan`` of ``cond``) against running every slot, with no, some and all slots present; and
the gradient through ``present_rows``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cdstraj_jax.models import encoders, geometry


def _units_of(key, prep):
    """A stand-in for one slot's sampler: its key's noise, shifted by its context."""
    return jax.random.normal(key, (3, 5, 2)) + prep["c"][None, None, :]


@pytest.mark.parametrize("fraction", [0.0, 0.3, 1.0])
def test_present_units_equal_every_slot(fraction):
    b, m, k = 5, 7, 3
    rng = np.random.default_rng(0)
    valid = jnp.asarray(rng.random((b, m)) < fraction)
    keys = jax.random.split(jax.random.key(0), b * m).reshape(b, m)
    prep = {"c": jnp.asarray(rng.standard_normal((b, m, 2)), jnp.float32)}
    got = jax.jit(lambda kk, p, v: geometry.present_units(_units_of, kk, p, v, k, (5, 2)))(
        keys, prep, valid
    )
    dense = jax.vmap(jax.vmap(_units_of))(keys, prep)
    want = jnp.where(valid[..., None, None, None], dense, 0.0)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_diffusion_chunk_sizes():
    assert geometry.diffusion_chunk(16, 20) == 4  # a quarter of one sample's slots
    assert geometry.diffusion_chunk(4096, 20) == geometry.DIFFUSION_CHUNK_ROWS // 20
    assert geometry.diffusion_chunk(1, 20) == 1
    assert geometry.diffusion_chunk(4096, 4096) == 1


@pytest.mark.parametrize("fraction", [0.0, 0.3, 1.0])
def test_present_rows_lstm_and_gradient(fraction):
    lstm = encoders.LSTM(3, 4, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(1)
    r, t = 11, 6
    x = jnp.asarray(rng.standard_normal((r, t, 3)), jnp.float32)
    present = rng.random(r) < fraction
    mask = jnp.asarray((rng.random((r, t)) < 0.7) & present[:, None])
    w = jnp.asarray(rng.standard_normal((r, t, 4)), jnp.float32)
    valid = jnp.any(mask, axis=-1)

    def chunked(x):
        y = encoders.present_rows(lambda a, mm: lstm(a, mm)[0], valid, (x, mask), (t, 4), x.dtype)
        return jnp.sum(y * w), y

    def dense(x):
        y = lstm(x, mask)[0]
        return jnp.sum(y * w), y

    (_, y1), g1 = jax.value_and_grad(chunked, has_aux=True)(x)
    (_, y2), g2 = jax.value_and_grad(dense, has_aux=True)(x)
    np.testing.assert_allclose(np.asarray(y1), np.asarray(y2), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=0, atol=1e-6)
    assert encoders.present_chunk(r) == 3  # a quarter of the rows, rounded up
