"""Geometry and unit helpers of the network: constant velocity, the units' spread, and
diffusing only the present neighbour slots.

These are pure functions of arrays; :mod:`cdstraj_jax.models.network` uses them, and
:func:`constant_velocity` is also the ``cv`` baseline (:mod:`cdstraj_jax.evaluation.baselines`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def constant_velocity(pos: jax.Array, mask: jax.Array, fut_len: int, lookback: int) -> jax.Array:
    """Constant-velocity extrapolation from the last valid history frame.

    The velocity is the mean displacement per frame over the last ``k ≤ lookback`` frames that
    are valid without a gap (0 with fewer than two valid frames).

    Args:
        pos: ``[..., H, 2]`` positions (metres; 0 where masked).
        mask: ``[..., H]`` bool.
        fut_len: ``F``.
        lookback: ``L`` frames.

    Returns:
        ``[..., F, 2]``: position ``p_last + v · (H − 1 − last + f)`` for ``f = 1 … F``.
    """
    h = pos.shape[-2]
    idx = jnp.arange(h)
    last = jnp.max(jnp.where(mask, idx, -1), axis=-1)  # [...], -1 if never valid
    lastc = jnp.maximum(last, 0)

    def at(i):
        return jnp.take_along_axis(pos, jnp.maximum(i, 0)[..., None, None], axis=-2)[..., 0, :]

    def valid_at(i):
        return jnp.take_along_axis(mask, jnp.maximum(i, 0)[..., None], axis=-1)[..., 0] & (i >= 0)

    ok = last >= 0
    k = jnp.zeros_like(last)
    for j in range(1, lookback + 1):
        ok = ok & valid_at(last - j)
        k = k + ok.astype(last.dtype)
    p_last = at(lastc)
    v = jnp.where((k > 0)[..., None], (p_last - at(lastc - k)) / jnp.maximum(k, 1)[..., None], 0)
    ahead = (h - 1 - lastc)[..., None] + jnp.arange(1, fut_len + 1)  # [..., F]
    return p_last[..., None, :] + ahead[..., None].astype(pos.dtype) * v[..., None, :]


def unit_spread(units: jax.Array, axis: int) -> jax.Array:
    """Standard deviation over the ``K`` units, unbiased for Gaussian units at every ``K``.

    ``s / c₄(K)`` with ``s`` the Bessel-corrected sample deviation and
    ``c₄(K) = √(2/(K−1)) Γ(K/2) / Γ((K−1)/2)``, so the spread feature has the same expectation
    with the few training units as with the ``K = 20`` of inference. 0 for ``K = 1``.
    """
    k = units.shape[axis]
    if k < 2:
        return jnp.zeros_like(jnp.take(units, 0, axis=axis))
    c4 = math.sqrt(2.0 / (k - 1)) * math.exp(math.lgamma(k / 2) - math.lgamma((k - 1) / 2))
    return jnp.std(units, axis=axis, ddof=1) / c4


DIFFUSION_CHUNK_ROWS = 512
"""Rows (agents × units) one chunk of :func:`present_units` diffuses at a time, at most."""


def diffusion_chunk(num_agents: int, num_units: int) -> int:
    """Agents per chunk of :func:`present_units`: ``DIFFUSION_CHUNK_ROWS // K`` (at least 1),
    at most a quarter of the ``num_agents`` slots (rounded up), so a small batch with few
    present neighbours also skips most of its absent slots."""
    return max(1, min(DIFFUSION_CHUNK_ROWS // num_units, -(-num_agents // 4)))


def inverse_permutation(order: jax.Array) -> jax.Array:
    """``inv`` with ``inv[order[j]] = j``: ``values[inv]`` puts row ``j`` of ``values`` (in
    ``order``) back at row ``order[j]``. A gather by it fills the output once, where scattering
    into zeros fills (and pages in) a second buffer of the whole output first."""
    return (
        jnp.zeros(order.shape, order.dtype).at[order].set(jnp.arange(order.size, dtype=order.dtype))
    )


def present_units(units_of, keys, prep, valid, num_units: int, shape: tuple[int, ...]):
    """``units_of(key, prep)`` for the present slots only: ``[B, M, K, *shape]``, 0 where absent.

    The ``B·M`` slots are ordered present first (stable), and a ``while`` loop diffuses
    chunks of :func:`diffusion_chunk` of them until every present slot is done: the work is
    the present neighbours' (rounded up to a chunk), not the padded slots'. Each slot keeps
    its own key and context, so its units are those of diffusing every slot; the absent
    slots' units (which every output masks) are 0. Nothing is differentiated through it (the
    sampler's inputs are under ``stop_gradient`` in training).

    Args:
        units_of: ``units_of(key, prep_i) -> [K, *shape]`` for one slot.
        keys: ``[B, M]`` PRNG keys.
        prep: a PyTree of ``[B, M, ...]`` arrays (the slots' hoisted contexts).
        valid: ``[B, M]`` bool, the slot is present.
        num_units: ``K``.
        shape: one unit's shape.
    """
    b, m = valid.shape
    p = b * m
    chunk = diffusion_chunk(p, num_units)
    n_max = -(-p // chunk)
    flat_valid = valid.reshape(p)
    order = jnp.argsort(~flat_valid, stable=True)
    padded = jnp.concatenate([order, jnp.zeros((n_max * chunk - p,), order.dtype)])
    key_data = jax.random.key_data(keys).reshape(p, -1)[padded]
    impl = jax.random.key_impl(keys)
    prep_f = jax.tree.map(lambda a: a.reshape(p, *a.shape[2:])[padded], prep)
    n_chunks = (jnp.sum(flat_valid, dtype=jnp.int32) + chunk - 1) // chunk
    dtype = jax.tree.leaves(prep)[0].dtype

    def body(i, buf):
        start = i * chunk
        k = jax.random.wrap_key_data(
            jax.lax.dynamic_slice_in_dim(key_data, start, chunk), impl=impl
        )
        pr = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, chunk), prep_f)
        return jax.lax.dynamic_update_slice_in_dim(buf, jax.vmap(units_of)(k, pr), start, 0)

    buf = jnp.zeros((n_max * chunk, num_units, *shape), dtype)
    buf = jax.lax.fori_loop(0, n_chunks, body, buf)
    units = buf[:p][inverse_permutation(order)]
    return jnp.where(flat_valid.reshape(p, *(1,) * (1 + len(shape))), units, 0.0).reshape(
        b, m, num_units, *shape
    )
