"""The gated attention block against its formula, and its one-query path against the general one."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cdstraj_jax.models.attention import GatedAttention

H, D_H, D, KV = 3, 5, 8, 6


def attention_block(seed=0):
    block = GatedAttention(D, KV, H, D_H, rngs=nnx.Rngs(seed))
    # Non-zero biases, so that the absorbed bias terms are exercised.
    rng = np.random.default_rng(seed)
    for lin in (block.q, block.k, block.v):
        lin.bias[...] = jnp.asarray(rng.normal(size=lin.bias.shape), jnp.float32)
    return block


def explicit(block, q, kv, mask):
    """``G`` and the weights from the formula in float64: every key projected."""
    p = {n: np.asarray(getattr(block, n).kernel[...], np.float64) for n in "qkv"}
    b = {n: np.asarray(getattr(block, n).bias[...], np.float64) for n in "qkv"}
    q, kv = np.asarray(q, np.float64), np.asarray(kv, np.float64)
    qh = (q @ p["q"] + b["q"]).reshape(*q.shape[:-1], H, D_H)
    kh = (kv @ p["k"] + b["k"]).reshape(*kv.shape[:-1], H, D_H)
    vh = (kv @ p["v"] + b["v"]).reshape(*kv.shape[:-1], H, D_H)
    logits = np.einsum("...qhd,...khd->...hqk", qh, kh) / np.sqrt(D_H)
    m = np.asarray(mask)[..., None, :, :]
    logits = np.where(m, logits, -np.inf)
    top = np.max(np.where(m, logits, -1e300), axis=-1, keepdims=True)
    e = np.where(m, np.exp(logits - top), 0.0)
    w = e / np.maximum(e.sum(-1, keepdims=True), 1e-300)
    ups = np.einsum("...hqk,...khd->...qhd", w, vh).reshape(*q.shape[:-1], H * D_H)
    g = block.gate(jnp.asarray(ups, jnp.float32))
    g = np.where(np.asarray(mask).any(-1, keepdims=True), np.asarray(g), 0.0)
    return g, w


@pytest.mark.parametrize("tq", [1, 4])
def test_attention_is_its_formula(tq):
    """One query (the absorbed projections) and several (every key projected) both give the
    formula's ``G`` and weights; a query without a valid key gets ``G = 0`` exactly."""
    block = attention_block()
    kq, kkv = jax.random.split(jax.random.key(1))
    q = jax.random.normal(kq, (2, 3, tq, D))
    kv = jax.random.normal(kkv, (2, 3, 7, KV))
    mask = np.random.default_rng(2).random((2, 3, tq, 7)) < 0.6
    mask[0, 1] = False  # no valid key for these queries
    g, w = block.attend(q, kv, jnp.asarray(mask))
    g_ref, w_ref = explicit(block, q, kv, mask)
    chex.assert_trees_all_close(np.asarray(w), w_ref, atol=1e-5, rtol=1e-5)
    chex.assert_trees_all_close(np.asarray(g), g_ref, atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(g[0, 1]), 0.0)
    np.testing.assert_array_equal(
        np.asarray(w)[~np.broadcast_to(mask[..., None, :, :], w.shape)], 0.0
    )


def test_one_query_path_matches_the_general_path_and_its_gradients():
    """A query attended alone (absorbed) and the same query as one of two rows (projected keys)
    give the same output, and the same gradient for every parameter and input."""
    block = attention_block(3)
    kq, kkv = jax.random.split(jax.random.key(4))
    q = jax.random.normal(kq, (5, 1, D))
    kv = jax.random.normal(kkv, (5, 9, KV))
    mask = jnp.asarray(np.random.default_rng(5).random((5, 1, 9)) < 0.5)
    graph, params = nnx.split(block)

    def out(params, q, kv, pair):
        blk = nnx.merge(graph, params)
        if pair:  # a second, different query row forces the general path
            y = blk(jnp.concatenate([q, 2 * q], -2), kv, jnp.concatenate([mask, mask], -2))
            return y[..., :1, :]
        return blk(q, kv, mask)

    chex.assert_trees_all_close(
        out(params, q, kv, False), out(params, q, kv, True), atol=1e-5, rtol=1e-5
    )
    loss = lambda p, q, kv, pair: jnp.sum(jnp.sin(out(p, q, kv, pair)))  # noqa: E731
    one = jax.grad(loss, argnums=(0, 1, 2))(params, q, kv, False)
    two = jax.grad(loss, argnums=(0, 1, 2))(params, q, kv, True)
    chex.assert_trees_all_close(one, two, atol=1e-5, rtol=1e-4)
