"""Encoders: the shared temporal LSTM encoder (eq. 1) and the transformer context encoder.

Every module here works on arrays with any number of leading axes (batch, agents, modes), so it
is written once for one sequence and applies to ``[batch, agents, ...]`` unchanged.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from cdstraj_jax.models.geometry import inverse_permutation


def sinusoidal_embedding(pos: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Transformer sinusoidal embedding ``[sin(p ω_j), cos(p ω_j)]``, ``ω_j = P^{-j/(dim/2)}``.

    Args:
        pos: ``[...]`` positions (history steps, or diffusion steps ``δ``), any real dtype.
        dim: even embedding width.
        max_period: ``P``.

    Returns:
        ``[..., dim]`` float32.
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(pos, jnp.float32)[..., None] * freqs
    emb = jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
    return emb


ENCODER_CHUNK_ROWS = 256
"""Sequences one chunk of :func:`present_rows` runs at a time, at most."""


def present_chunk(rows: int) -> int:
    """Rows per chunk of :func:`present_rows` for ``rows`` rows."""
    return max(1, min(ENCODER_CHUNK_ROWS, -(-rows // 4)))


def present_rows(fn, valid: jax.Array, xs, out_shape: tuple[int, ...], dtype) -> jax.Array:
    """``fn(*xs)`` on the rows where ``valid`` is True; 0 on the others.

    For a function whose result on an invalid row is 0 and that treats its rows
    independently (the masked LSTM on an agent with no valid step). The rows are ordered valid
    first (stable) and split into chunks of at most :data:`ENCODER_CHUNK_ROWS` (and at most a
    quarter of the rows, rounded up); a ``scan`` over the chunks runs ``fn`` on a chunk only
    while it holds a valid row (``lax.cond``), so the work is the valid rows' (rounded up to a
    chunk), not the padded slots'. Differentiable: the gradient's scan skips the same chunks.

    Args:
        fn: ``fn(*chunk_xs) -> [chunk, *out_shape]``.
        valid: ``[R]`` bool.
        xs: a tuple of ``[R, ...]`` arrays.
        out_shape: the shape of one row's result.
        dtype: its dtype.

    Returns:
        ``[R, *out_shape]``.
    """
    r = valid.shape[0]
    chunk = present_chunk(r)
    n = -(-r // chunk)
    order = jnp.argsort(~valid, stable=True)
    padded = jnp.concatenate([order, jnp.zeros((n * chunk - r,), order.dtype)])
    xs_c = tuple(a[padded].reshape(n, chunk, *a.shape[1:]) for a in xs)
    count = jnp.sum(valid, dtype=jnp.int32)
    zeros = jnp.zeros((chunk, *out_shape), dtype)

    def body(_, inp):
        i, xi = inp
        y = jax.lax.cond(i * chunk < count, lambda a: fn(*a).astype(dtype), lambda a: zeros, xi)
        return None, y

    _, ys = jax.lax.scan(body, None, (jnp.arange(n), xs_c))
    out = ys.reshape(n * chunk, *out_shape)[:r][inverse_permutation(order)]
    return jnp.where(valid.reshape(r, *(1,) * len(out_shape)), out, 0.0)


class LSTM(nnx.Module):
    """A masked LSTM layer run with ``lax.scan`` over the time axis.

    ``(i, f, g, o) = W_x x_t + b + W_h h_{t−1}`` (``4 · hidden (in + hidden + 1)`` parameters;
    PyTorch's two bias vectors are redundant and merged). The input projection ``W_x x_t + b``
    is computed for all steps at once outside the scan (one large matmul), and only
    ``W_h h_{t−1}`` runs inside it. The forget-gate bias starts at 1. At a step with
    ``mask == False`` the state is carried unchanged and the output is the carried ``h``
    (zeros before the first valid step), so an absent frame is skipped rather than read as a
    zero position.

    Args:
        in_dim: input width.
        hidden: state width.
        rngs: parameter RNG.
    """

    def __init__(self, in_dim: int, hidden: int, *, rngs: nnx.Rngs):
        self.hidden = hidden
        self.input = nnx.Linear(in_dim, 4 * hidden, rngs=rngs)
        self.recurrent = nnx.Linear(hidden, 4 * hidden, use_bias=False, rngs=rngs)
        self.input.bias[...] = self.input.bias[...].at[hidden : 2 * hidden].set(1.0)

    def _step(self):
        """The scan body ``((h, c), (W_x x_t + b, mask_t | None)) -> ((h', c'), h')``."""

        def step(carry, inp):
            h, c = carry
            z, mt = inp
            z = z + self.recurrent(h)
            i, f, g, o = jnp.split(z, 4, axis=-1)
            c2 = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h2 = jax.nn.sigmoid(o) * jnp.tanh(c2)
            if mt is not None:
                h2 = jnp.where(mt[..., None], h2, h)
                c2 = jnp.where(mt[..., None], c2, c)
            return (h2, c2), h2

        return step

    def __call__(
        self, x: jax.Array, mask: jax.Array | None = None
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        """Runs the sequence.

        Args:
            x: ``[..., T, in]``.
            mask: ``[..., T]`` bool or None (all valid).

        Returns:
            ``outputs [..., T, hidden]`` and the final ``(h, c)``, each ``[..., hidden]``.
        """
        zeros = jnp.zeros(x.shape[:-2] + (self.hidden,), x.dtype)
        xw = jnp.moveaxis(self.input(x), -2, 0)  # [T, ..., 4h], all steps in one matmul
        step = self._step()
        xs = (xw, None if mask is None else jnp.moveaxis(mask, -1, 0))
        final, ys = jax.lax.scan(step, (zeros, zeros), xs)
        return jnp.moveaxis(ys, 0, -2), final

    def repeat(self, x: jax.Array, steps: int, readout=None) -> jax.Array:
        """Runs ``steps`` steps with the same input ``x [..., in]`` at each (the decoder).

        The input projection is computed once. Returns ``[..., steps, hidden]``, or with
        ``readout`` (a map ``[..., hidden] -> [..., out]``) ``[..., steps, out]``: applied
        inside the scan, so the hidden states of every step are never stacked.
        """
        zeros = jnp.zeros(x.shape[:-1] + (self.hidden,), x.dtype)
        xw = self.input(x)
        step = self._step()
        read = (lambda h: h) if readout is None else readout

        def body(carry, _):
            carry, h = step(carry, (xw, None))
            return carry, read(h)

        _, ys = jax.lax.scan(body, (zeros, zeros), None, length=steps)
        return jnp.moveaxis(ys, 0, -2)


class TemporalEncoder(nnx.Module):
    """Paper eq. 1: ``F^t = LeakyReLU(FC(x^t))`` per step, then one LSTM shared by all agents.

    Gives ``H_0 [T_p, D]`` for the target and ``H̄_i [T_p, D]`` for every neighbour. With
    ``use_lstm=False`` (ablation Model B) the LSTM is replaced by a per-step linear map to ``D``
    plus a fixed sinusoidal encoding of the step index, so that the later attentions are not
    blind to the order of the steps.

    Args:
        embed_dim: width of ``F^t`` (32).
        dim: ``D`` (64).
        leaky_slope: LeakyReLU negative slope.
        use_lstm: the LSTM (True) or the Model-B per-step map.
        rngs: parameter RNG.
    """

    def __init__(
        self, embed_dim: int, dim: int, *, leaky_slope: float, use_lstm: bool, rngs: nnx.Rngs
    ):
        self.leaky_slope, self.use_lstm, self.dim = leaky_slope, use_lstm, dim
        self.embed = nnx.Linear(2, embed_dim, rngs=rngs)
        if use_lstm:
            self.lstm = LSTM(embed_dim, dim, rngs=rngs)
        else:
            self.proj = nnx.Linear(embed_dim, dim, rngs=rngs)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """Encodes trajectories.

        Args:
            x: ``[..., T, 2]`` scaled positions in the target's frame (0 where masked).
            mask: ``[..., T]`` bool, the agent is present at that step.

        Returns:
            ``[..., T, D]``; with the LSTM a masked step repeats the last valid state.
        """
        f = jax.nn.leaky_relu(self.embed(x), self.leaky_slope)
        if self.use_lstm:
            lead, (t, e) = x.shape[:-2], f.shape[-2:]
            rows = math.prod(lead)
            out = present_rows(
                lambda fc, mc: self.lstm(fc, mc)[0],
                jnp.any(mask, axis=-1).reshape(rows),
                (f.reshape(rows, t, e), mask.reshape(rows, t)),
                (t, self.dim),
                f.dtype,
            )
            return out.reshape(*lead, t, self.dim)
        t = x.shape[-2]
        out = self.proj(f) + sinusoidal_embedding(jnp.arange(t), self.dim)
        return jnp.where(mask[..., None], out, 0.0)


class SelfAttention(nnx.Module):
    """Plain multi-head self-attention with a key mask (``4 (d² + d)`` parameters)."""

    def __init__(self, dim: int, num_heads: int, *, rngs: nnx.Rngs):
        if dim % num_heads:
            raise ValueError(f"context_dim {dim} is not divisible by context_heads {num_heads}")
        self.num_heads = num_heads
        self.q = nnx.Linear(dim, dim, rngs=rngs)
        self.k = nnx.Linear(dim, dim, rngs=rngs)
        self.v = nnx.Linear(dim, dim, rngs=rngs)
        self.o = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x: jax.Array, key_mask: jax.Array) -> jax.Array:
        """``x [..., A, d]``, ``key_mask [..., A]`` (at least one True) ``-> [..., A, d]``."""
        h = self.num_heads
        split = lambda y: y.reshape(*y.shape[:-1], h, y.shape[-1] // h)  # noqa: E731
        q, k, v = split(self.q(x)), split(self.k(x)), split(self.v(x))
        logits = jnp.einsum("...qhd,...khd->...hqk", q, k) / jnp.sqrt(jnp.float32(q.shape[-1]))
        m = key_mask[..., None, None, :]
        w = jnp.where(m, jax.nn.softmax(jnp.where(m, logits, -1e30), axis=-1), 0.0)
        out = jnp.einsum("...hqk,...khd->...qhd", w, v)
        return self.o(out.reshape(*out.shape[:-2], -1))


class TransformerLayer(nnx.Module):
    """Pre-norm transformer encoder layer: ``x + MHA(LN x)``, then ``x + FFN(LN x)`` (GELU)."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, *, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(dim, rngs=rngs)
        self.attn = SelfAttention(dim, num_heads, rngs=rngs)
        self.norm2 = nnx.LayerNorm(dim, rngs=rngs)
        self.ffn1 = nnx.Linear(dim, ffn_dim, rngs=rngs)
        self.ffn2 = nnx.Linear(ffn_dim, dim, rngs=rngs)

    def __call__(self, x: jax.Array, key_mask: jax.Array) -> jax.Array:
        x = x + self.attn(self.norm1(x), key_mask)
        return x + self.ffn2(jax.nn.gelu(self.ffn1(self.norm2(x))))


class ContextEncoder(nnx.Module):
    """The transformer context encoder of the characterized diffusion: ``C_encoder``.

    One token per agent (the target first, then the neighbour slots): the agent's whole history
    (scaled positions, flattened) and its step mask, mapped to ``d``; the target token gets a
    learned type embedding added. ``context_layers`` pre-norm transformer layers attend across
    the agents (absent neighbours are masked out as keys), and a final layer norm gives
    ``C_encoder [1 + N, d]``, the social context of every agent.

    Args:
        hist_len: ``T_p``.
        dim: ``d`` (128).
        num_layers: transformer layers (2).
        num_heads: heads (4).
        ffn_dim: feed-forward width (256).
        rngs: parameter RNG.
    """

    def __init__(
        self,
        hist_len: int,
        dim: int,
        num_layers: int,
        num_heads: int,
        ffn_dim: int,
        *,
        rngs: nnx.Rngs,
    ):
        self.token = nnx.Linear(3 * hist_len, dim, rngs=rngs)
        self.target_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(), (dim,)))
        self.layers = nnx.List(
            [TransformerLayer(dim, num_heads, ffn_dim, rngs=rngs) for _ in range(num_layers)]
        )
        self.norm = nnx.LayerNorm(dim, rngs=rngs)

    def __call__(self, hist: jax.Array, mask: jax.Array, valid: jax.Array) -> jax.Array:
        """Encodes the scene.

        Args:
            hist: ``[..., A, T, 2]`` scaled positions (agent 0 the target; 0 where masked).
            mask: ``[..., A, T]`` bool step masks.
            valid: ``[..., A]`` bool, agent present (the target always is).

        Returns:
            ``C_encoder [..., A, d]``.
        """
        tok = jnp.concatenate(
            [hist.reshape(*hist.shape[:-2], -1), mask.astype(hist.dtype)], axis=-1
        )
        x = self.token(tok)
        x = x.at[..., 0, :].add(self.target_embed[...])
        for layer in self.layers:
            x = layer(x, valid)
        return self.norm(x)
