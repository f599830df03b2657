"""What the network predicts for a batch: :class:`Outputs`, a PyTree."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "mode_log_probs",
        "lat_log_probs",
        "lon_log_probs",
        "mu",
        "sigma",
        "rho",
        "nbr_pred",
        "nbr_pred_mask",
        "nbr_spread",
        "nbr_units",
        "eps_loss",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class Outputs:
    """What the network predicts for a batch (a PyTree; absent parts are ``None``).

    Attributes:
        mode_log_probs: ``[B, M]`` ``log P(m) = log P(lat) + log P(lon)``, modes lateral-major
            (``m = lat · 2 + lon``, ``M = 6``); ``M = 1`` and 0 for the single-mode ablation.
        lat_log_probs: ``[B, 3]`` ``log P_lat`` (keep, left, right), or None (Model E).
        lon_log_probs: ``[B, 2]`` ``log P_lon`` (normal, braking), or None (Model E).
        mu: ``[B, M, F, 2]`` means of the target's future, metres, target frame.
        sigma: ``[B, M, F, 2]`` standard deviations ``(σx, σy)``, metres.
        rho: ``[B, M, F]`` correlations ``ρ ∈ (−1, 1)``.
        nbr_pred: ``[B, N, F, 2]`` ``Ŷ_i``, the neighbours' futures from ``Ω``, metres, target
            frame; 0 where ``nbr_pred_mask`` is False. None without the diffusion branch.
        nbr_pred_mask: ``[B, N]`` bool, slot ``i`` was diffused (present and among the
            ``max_neighbours`` nearest).
        nbr_spread: ``[B, N, F, 2]`` standard deviation of the K units, metres.
        nbr_units: ``[B, N, K, F, 2]`` the K denoised units as futures, metres, when asked.
        eps_loss: scalar denoising loss of the diffusion branch (training only): the ε-loss,
            or the x₀- or v-loss under ``diffusion.prediction``.
    """

    mode_log_probs: jax.Array
    lat_log_probs: jax.Array | None
    lon_log_probs: jax.Array | None
    mu: jax.Array
    sigma: jax.Array
    rho: jax.Array
    nbr_pred: jax.Array | None = None
    nbr_pred_mask: jax.Array | None = None
    nbr_spread: jax.Array | None = None
    nbr_units: jax.Array | None = None
    eps_loss: jax.Array | None = None

    @property
    def mode_probs(self) -> jax.Array:
        """``[B, M]`` ``P(m)``."""
        return jnp.exp(self.mode_log_probs)

    @property
    def lat_probs(self) -> jax.Array | None:
        return None if self.lat_log_probs is None else jnp.exp(self.lat_log_probs)

    @property
    def lon_probs(self) -> jax.Array | None:
        return None if self.lon_log_probs is None else jnp.exp(self.lon_log_probs)
