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


def test_lstm_repeat_readout_inside_the_scan():
    """``repeat(x, steps, readout=f)`` is ``f`` of every step of ``repeat(x, steps)``, its
    gradient too (the decoder reads its 5 Gaussian parameters out inside the scan)."""
    lstm = encoders.LSTM(3, 8, rngs=nnx.Rngs(0))
    out = nnx.Linear(8, 5, rngs=nnx.Rngs(1))
    x = jnp.asarray(np.random.default_rng(2).standard_normal((4, 6, 3)), jnp.float32)

    def inside(x):
        return lstm.repeat(x, 7, readout=out)

    def after(x):
        return out(lstm.repeat(x, 7))

    y1, y2 = inside(x), after(x)
    assert y1.shape == (4, 6, 7, 5) and lstm.repeat(x, 7).shape == (4, 6, 7, 8)
    np.testing.assert_allclose(np.asarray(y1), np.asarray(y2), rtol=1e-6, atol=1e-6)
    g1 = jax.grad(lambda a: jnp.sum(jnp.sin(inside(a))))(x)
    g2 = jax.grad(lambda a: jnp.sum(jnp.sin(after(a))))(x)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=1e-5, atol=1e-6)
    # the readout changes the result: it is applied, not ignored
    assert not np.allclose(np.asarray(y1), np.asarray(lstm.repeat(x, 7))[..., :5])


def test_inverse_permutation_undoes_the_order():
    order = jnp.asarray(np.random.default_rng(3).permutation(13), jnp.int32)
    inv = geometry.inverse_permutation(order)
    np.testing.assert_array_equal(np.asarray(inv[order]), np.arange(13))
    values = jnp.arange(13.0) ** 2
    np.testing.assert_array_equal(np.asarray(values[order][inv]), np.asarray(values))
