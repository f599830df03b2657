"""Gated multi-head attention: the spatial encoder, the ST fusion and the confidence fusion.

One module, :class:`GatedAttention`, implements the attention block the paper uses three times
(in the STDAN form it inherits):

* multi-head scaled dot-product attention ``Υ = concat_h softmax(Q_h K_hᵀ / √d_h) V_h`` with
  ``Q = W_Q q``, ``K = W_K kv``, ``V = W_V kv`` (paper eq. for the spatial encoder, 4 heads of
  48);
* the head gate ``G = κ(Υ) ⊙ σ(κ'(Υ))``, two linear maps from ``heads · d_h`` to ``D`` and a
  sigmoid (a GLU);
* the residual and layer norm of STDAN's "add & norm": ``out = LayerNorm(q + G)``.

With one query (the spatial encoder's target at each step, the confidence fusion's target),
the key and value projections are absorbed into the query rather than applied to every key:
``Q_h · K_h,k = (W_K,hᵀ Q_h) · kv_k + Q_h · b_K,h`` and ``Υ_h = W_V,hᵀ (Σ_k w_hk kv_k) +
b_V,h Σ_k w_hk``, the same function with ``heads · kv_dim`` multiply-adds per key instead of
``2 · kv_dim · heads · d_h`` (the spatial encoder attends over every neighbour slot at every
history step, so its key projections were the largest matmuls of the train step).

Masking: a key with ``mask == False`` gets a logit of ``-1e30`` (finite, so no NaN reaches the
softmax or its gradient), and a query row with no valid key gets ``G = 0`` exactly (a
``where``, not a multiplication), so ``out = LayerNorm(q)``: a target without neighbours is
encoded by its own history alone, and nothing an absent key holds can reach the output.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

NEG_INF = -1e30


class Gate(nnx.Module):
    """The head gate ``G = κ(Υ) ⊙ σ(κ'(Υ))`` (a gated linear unit).

    Args:
        in_dim: width of ``Υ`` (``heads · head_dim``).
        out_dim: ``D``.
        rngs: parameter RNG.
    """

    def __init__(self, in_dim: int, out_dim: int, *, rngs: nnx.Rngs):
        self.value = nnx.Linear(in_dim, out_dim, rngs=rngs)
        self.gate = nnx.Linear(in_dim, out_dim, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """``[..., in_dim] -> [..., out_dim]``."""
        return self.value(x) * jax.nn.sigmoid(self.gate(x))


class GatedAttention(nnx.Module):
    """Multi-head attention, head gate, residual and layer norm (``q`` attends to ``kv``).

    Args:
        query_dim: width of the queries ``q`` (= ``D``, the output width, for the residual).
        kv_dim: width of the keys/values ``kv``.
        num_heads: heads (4).
        head_dim: width per head (48).
        rngs: parameter RNG.
    """

    def __init__(
        self, query_dim: int, kv_dim: int, num_heads: int, head_dim: int, *, rngs: nnx.Rngs
    ):
        inner = num_heads * head_dim
        self.num_heads, self.head_dim = num_heads, head_dim
        self.q = nnx.Linear(query_dim, inner, rngs=rngs)
        self.k = nnx.Linear(kv_dim, inner, rngs=rngs)
        self.v = nnx.Linear(kv_dim, inner, rngs=rngs)
        self.gate = Gate(inner, query_dim, rngs=rngs)
        self.norm = nnx.LayerNorm(query_dim, rngs=rngs)

    def attend(self, q: jax.Array, kv: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The gated attention term ``G`` and the attention weights, without the residual.

        Args:
            q: ``[..., Tq, query_dim]`` queries.
            kv: ``[..., Tk, kv_dim]`` keys/values.
            mask: ``[..., Tq, Tk]`` bool, True where a key may be attended to.

        Returns:
            ``G [..., Tq, query_dim]`` (exactly 0 on rows without a valid key) and the weights
            ``[..., heads, Tq, Tk]`` (0 on masked keys).
        """
        h, d = self.num_heads, self.head_dim
        split = lambda x: x.reshape(*x.shape[:-1], h, d)  # noqa: E731
        qh = split(self.q(q))
        m = mask[..., None, :, :]
        one_query = q.shape[-2] == 1
        if one_query:  # the projections absorbed into the query (module docstring)
            wk, bk = self.k.kernel[...].reshape(-1, h, d), self.k.bias[...].reshape(h, d)
            qk = jnp.einsum("...qhd,chd->...qhc", qh, wk)  # [..., 1, h, kv_dim]
            logits = jnp.einsum("...qhc,...kc->...hqk", qk, kv)
            logits = logits + jnp.einsum("...qhd,hd->...hq", qh, bk)[..., None]
        else:
            kh = split(self.k(kv))
            logits = jnp.einsum("...qhd,...khd->...hqk", qh, kh)
        logits = jnp.where(m, logits / jnp.sqrt(jnp.float32(d)), NEG_INF)
        w = jnp.where(m, jax.nn.softmax(logits, axis=-1), 0.0)
        if one_query:
            wv, bv = self.v.kernel[...].reshape(-1, h, d), self.v.bias[...].reshape(h, d)
            pooled = jnp.einsum("...hqk,...kc->...qhc", w, kv)  # Σ_k w kv: [..., 1, h, kv_dim]
            ups = jnp.einsum("...qhc,chd->...qhd", pooled, wv)
            ups = ups + jnp.swapaxes(w.sum(-1), -1, -2)[..., None] * bv
        else:
            ups = jnp.einsum("...hqk,...khd->...qhd", w, split(self.v(kv)))
        ups = ups.reshape(*ups.shape[:-2], h * d)
        any_valid = jnp.any(mask, axis=-1, keepdims=True)
        return jnp.where(any_valid, self.gate(ups), 0.0), w

    def __call__(self, q: jax.Array, kv: jax.Array, mask: jax.Array) -> jax.Array:
        """``LayerNorm(q + G)``: ``[..., Tq, query_dim]`` (shapes as :meth:`attend`)."""
        g, _ = self.attend(q, kv, mask)
        return self.norm(q + g)


class SpatialAttention(nnx.Module):
    """The spatial encoder (paper §3.2): at every history step the target attends to its
    neighbours.

    ``S_t = LayerNorm(H_{0,t} + κ(Υ_t) ⊙ σ(κ'(Υ_t)))``, ``Υ_t = MHA(H_{0,t}, {H̄_{i,t}}_i)``. The
    neighbours enter as a set (no slot encoding); where they are lies in their encodings, which
    are computed from positions in the target's frame.

    Args:
        dim: ``D``.
        num_heads: heads.
        head_dim: width per head.
        rngs: parameter RNG.
    """

    def __init__(self, dim: int, num_heads: int, head_dim: int, *, rngs: nnx.Rngs):
        self.attn = GatedAttention(dim, dim, num_heads, head_dim, rngs=rngs)

    def __call__(self, h_target: jax.Array, h_nbrs: jax.Array, mask: jax.Array) -> jax.Array:
        """Spatial interaction per step.

        Args:
            h_target: ``[..., T, D]`` the target's encodings ``H_0``.
            h_nbrs: ``[..., N, T, D]`` the neighbours' encodings ``H̄_i``.
            mask: ``[..., N, T]`` bool, neighbour ``i`` present at step ``t``.

        Returns:
            ``S [..., T, D]``.
        """
        q = h_target[..., :, None, :]  # [..., T, 1, D]
        kv = jnp.swapaxes(h_nbrs, -3, -2)  # [..., T, N, D]
        m = jnp.swapaxes(mask, -2, -1)[..., :, None, :]  # [..., T, 1, N]
        return self.attn(q, kv, m)[..., 0, :]


class TemporalAttention(nnx.Module):
    """The ST fusion (paper §3.3): self-attention across the ``T_p`` history steps of ``S``.

    ``U = LayerNorm(S + κ(Υ) ⊙ σ(κ'(Υ)))``, ``Υ = MHA(S, S)``, same normalisation and gating
    as the spatial encoder, with separate weights.

    Args:
        dim: ``D``.
        num_heads: heads.
        head_dim: width per head.
        rngs: parameter RNG.
    """

    def __init__(self, dim: int, num_heads: int, head_dim: int, *, rngs: nnx.Rngs):
        self.attn = GatedAttention(dim, dim, num_heads, head_dim, rngs=rngs)

    def __call__(self, s: jax.Array) -> jax.Array:
        """``S [..., T, D] -> U [..., T, D]``."""
        t = s.shape[-2]
        mask = jnp.ones(s.shape[:-2] + (t, t), bool)
        return self.attn(s, s, mask)
