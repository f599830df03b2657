"""The noise estimator ``ε_θ(Ĉ^{δ}, C_encoder, δ)`` and ``Ω``, the K-units → future map.

``ε_θ`` is an MLP over the flattened noisy future (``F · 2``) whose every layer is conditioned
on the agent's social context ``c`` (from the context encoder) and a sinusoidal embedding of
the paper step ``δ = t + 1``, in the concat-squash form of MID (Gu et al. 2022)::

    y = (W x + b) ⊙ σ(A_c c + A_δ e(δ) + a) + B_c c + B_δ e(δ)

The context terms ``A_c c`` and ``B_c c`` do not change across the reverse steps, so
:meth:`NoiseEstimator.prepare` computes them once per agent and the reverse-step scan only adds
the (tiny) step terms: per step the cost is the main ``W x`` path alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from cdstraj_jax.models.encoders import sinusoidal_embedding


class ConcatSquash(nnx.Module):
    """One concat-squash layer, split into its context and step parts.

    Parameters: ``W [in, out]``, ``b``, ``A = [A_c; A_δ] [c + e, out]``, ``a``,
    ``B = [B_c; B_δ] [c + e, out]`` (no bias).
    """

    def __init__(
        self, in_dim: int, out_dim: int, context_dim: int, time_dim: int, *, rngs: nnx.Rngs
    ):
        self.main = nnx.Linear(in_dim, out_dim, rngs=rngs)
        self.gate_ctx = nnx.Linear(context_dim, out_dim, rngs=rngs)
        self.gate_time = nnx.Linear(time_dim, out_dim, use_bias=False, rngs=rngs)
        self.bias_ctx = nnx.Linear(context_dim, out_dim, use_bias=False, rngs=rngs)
        self.bias_time = nnx.Linear(time_dim, out_dim, use_bias=False, rngs=rngs)

    def prepare(self, c: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The step-invariant context terms ``(A_c c + a, B_c c)``, each ``[..., out]``."""
        return self.gate_ctx(c), self.bias_ctx(c)

    def __call__(self, x: jax.Array, prepared, temb: jax.Array) -> jax.Array:
        g, b = prepared
        gate = jax.nn.sigmoid(g + self.gate_time(temb))
        return self.main(x) * gate + b + self.bias_time(temb)


class NoiseEstimator(nnx.Module):
    """``ε_θ``: MLP noise estimator with concat-squash conditioning (paper eq. for ``ε_θ``).

    Args:
        fut_len: ``F``; the data is ``[F, 2]``.
        context_dim: width of ``C_encoder`` (128).
        hidden: hidden widths (3 × 256).
        time_dim: sinusoidal step-embedding width (64).
        rngs: parameter RNG.
    """

    def __init__(
        self,
        fut_len: int,
        context_dim: int,
        hidden: tuple[int, ...],
        time_dim: int,
        *,
        rngs: nnx.Rngs,
    ):
        self.fut_len, self.time_dim = fut_len, time_dim
        dims = (2 * fut_len, *hidden, 2 * fut_len)
        self.layers = nnx.List(
            [
                ConcatSquash(a, b, context_dim, time_dim, rngs=rngs)
                for a, b in zip(dims[:-1], dims[1:], strict=True)
            ]
        )

    def prepare(self, context: jax.Array) -> tuple:
        """Hoists the step-invariant work: ``context [..., d]`` → per-layer context terms."""
        return tuple(layer.prepare(context) for layer in self.layers)

    def __call__(self, x_t: jax.Array, t: jax.Array, prepared: tuple) -> jax.Array:
        """Predicts the noise.

        Args:
            x_t: ``[..., F, 2]`` noisy (scaled, residual) futures ``Ĉ^δ``.
            t: integer steps ``t = δ − 1``, a scalar or ``[...]`` matching ``x_t``'s leading axes.
            prepared: :meth:`prepare` of the context; its leading axes broadcast against
                ``x_t``'s (e.g. one context for ``K`` units: ``[1, ·]`` or unbatched).

        Returns:
            ``ε̂ [..., F, 2]``.
        """
        lead = x_t.shape[:-2]
        temb = sinusoidal_embedding(jnp.asarray(t) + 1, self.time_dim)  # [..., e] or [e]
        h = x_t.reshape(*lead, 2 * self.fut_len)
        last = len(self.layers) - 1
        for i, (layer, prep) in enumerate(zip(self.layers, prepared, strict=True)):
            h = layer(h, prep, temb)
            if i < last:
                h = jax.nn.silu(h)
        return h.reshape(*lead, self.fut_len, 2)


class Omega(nnx.Module):
    """``Ω``: the ``K`` denoised units of a neighbour → its future ``Ŷ_i``.

    The units are i.i.d. samples, so ``Ω`` is a DeepSets map, symmetric in the units and
    defined for any ``K`` (training uses fewer units than inference):
    ``Ŷ = ρ(mean_k φ(unit_k))`` with ``φ``, ``ρ`` two-layer MLPs (SiLU); ``φ``'s last layer
    is applied to the mean (it is affine, so the mean commutes with it).

    Args:
        fut_len: ``F``.
        hidden: width of ``φ`` and ``ρ`` (128).
        rngs: parameter RNG.
    """

    def __init__(self, fut_len: int, hidden: int, *, rngs: nnx.Rngs):
        self.fut_len = fut_len
        d = 2 * fut_len
        self.phi1 = nnx.Linear(d, hidden, rngs=rngs)
        self.phi2 = nnx.Linear(hidden, hidden, rngs=rngs)
        self.rho1 = nnx.Linear(hidden, hidden, rngs=rngs)
        self.rho2 = nnx.Linear(hidden, d, rngs=rngs)

    def __call__(self, units: jax.Array) -> jax.Array:
        """``units [..., K, F, 2]`` (scaled residuals) ``-> Ŷ [..., F, 2]`` (same units)."""
        x = units.reshape(*units.shape[:-2], 2 * self.fut_len)
        # φ's second layer is affine, so the mean over the K units goes before it:
        # mean_k(W h_k + b) = W mean_k(h_k) + b, the same map on K times fewer rows.
        pooled = self.phi2(jnp.mean(jax.nn.silu(self.phi1(x)), axis=-2))
        y = self.rho2(jax.nn.silu(self.rho1(jax.nn.silu(pooled))))
        return y.reshape(*y.shape[:-1], self.fut_len, 2)
