"""Maneuver heads and LSTM decoders with bivariate-Gaussian outputs (paper §3.5).

Modes are ordered lateral-major, ``m = lat · 2 + lon`` (keep/normal, keep/braking, left/normal,
…), the order of :func:`cdstraj_jax.viz.mode_names`. ``P(m) = P(lat) P(lon)``.

Each output step is a bivariate Gaussian ``(μx, μy, σx, σy, ρ)``: with ``z`` the decoder's
5 raw outputs and ``s`` the position scale (metres), ``μ = base + s · z_{0:2}``,
``σ = s · exp(z_{2:4})``, ``ρ = tanh(z_4)``, where ``base`` is the constant-velocity
extrapolation of the target (or 0, see ``ModelConfig.residual_to_cv``). With
``ModelConfig.residual_increments`` the means sum per-frame increments instead:
``μ_t = base_t + (s / F) Σ_{τ ≤ t} z_{τ, 0:2}``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from cdstraj_jax.models.encoders import LSTM

NUM_LAT = 3
NUM_LON = 2
NUM_MODES = NUM_LAT * NUM_LON


def mode_onehots() -> jax.Array:
    """``[6, 5]``: row ``m = lat · 2 + lon`` is ``[onehot_3(lat), onehot_2(lon)]``."""
    lat = jnp.repeat(jnp.eye(NUM_LAT), NUM_LON, axis=0)
    lon = jnp.tile(jnp.eye(NUM_LON), (NUM_LAT, 1))
    return jnp.concatenate([lat, lon], axis=-1)


def mode_index(lat: jax.Array, lon: jax.Array) -> jax.Array:
    """The mode of a (lateral, longitudinal) maneuver pair: ``lat · 2 + lon``."""
    return jnp.asarray(lat, jnp.int32) * NUM_LON + jnp.asarray(lon, jnp.int32)


def gaussian_params(raw: jax.Array, base: jax.Array, scale: float, increments: bool = False):
    """``raw [..., F, 5]`` → ``(μ [..., F, 2], σ [..., F, 2], ρ [..., F])`` in metres.

    Args:
        raw: decoder outputs.
        base: ``[..., F, 2]`` (broadcastable) offset of the means, metres.
        scale: metres per unit of ``raw``.
        increments: the means' outputs are per-frame increments of the offset from ``base``
            (``μ_t = base_t + (s / F) Σ_{τ ≤ t} z_τ``; a constant ``z`` reaches ``s z`` at the
            last frame ``F``, as the plain ``μ_t = base_t + s z_t`` does). Static.
    """
    z = raw[..., :2]
    if increments:
        # Divided by F so that the two parametrisations have the same range at the horizon
        # and the near-zero initial decoder (TrajectoryDecoder) stays near ``base`` in both.
        z = jnp.cumsum(z, axis=-2) / raw.shape[-2]
    mu = base + scale * z
    sigma = scale * jnp.exp(raw[..., 2:4])
    rho = jnp.tanh(raw[..., 4])
    return mu, sigma, rho


class ManeuverHeads(nnx.Module):
    """``P_lat`` (keep, left, right) and ``P_lon`` (normal, braking): softmax of linear maps."""

    def __init__(self, dim: int, *, rngs: nnx.Rngs):
        self.lat = nnx.Linear(dim, NUM_LAT, rngs=rngs)
        self.lon = nnx.Linear(dim, NUM_LON, rngs=rngs)

    def __call__(self, g: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``g [..., D]`` → log-probabilities ``([..., 3], [..., 2])``."""
        return jax.nn.log_softmax(self.lat(g)), jax.nn.log_softmax(self.lon(g))


class TrajectoryDecoder(nnx.Module):
    """CS-LSTM decoder: the condition vector fed at every future step, LSTM, linear to 5.

    The last linear map starts near zero (see ``docs/architecture.md``, "Choices").

    Args:
        in_dim: width of the condition vector.
        hidden: LSTM width (128).
        fut_len: ``F``.
        rngs: parameter RNG.
    """

    def __init__(self, in_dim: int, hidden: int, fut_len: int, *, rngs: nnx.Rngs):
        self.fut_len = fut_len
        self.lstm = LSTM(in_dim, hidden, rngs=rngs)
        # Near-zero (1e-2 of the usual variance, not exactly zero, so gradients still reach
        # the LSTM) so that an untrained decoder predicts ``base`` (constant velocity with
        # ``residual_to_cv``) with σ ≈ scale: on a few thousand windows, learning a correction
        # to a good prior beats unlearning a random one.
        init = nnx.initializers.variance_scaling(1e-2, "fan_in", "truncated_normal")
        self.out = nnx.Linear(hidden, 5, kernel_init=init, rngs=rngs)

    def __call__(self, cond: jax.Array) -> jax.Array:
        """``cond [..., in_dim]`` → raw Gaussian parameters ``[..., F, 5]``."""
        return self.lstm.repeat(cond, self.fut_len, readout=self.out)


class ManeuverDecoder(nnx.Module):
    """The maneuver-based multimodal decoder: ``P(Y) = Σ_m P(Y | lat, lon) P(lat) P(lon)``.

    Args:
        dim: width of the fused feature ``g``.
        hidden: decoder LSTM width.
        fut_len: ``F``.
        rngs: parameter RNG.
    """

    num_modes = NUM_MODES

    def __init__(self, dim: int, hidden: int, fut_len: int, *, rngs: nnx.Rngs):
        self.heads = ManeuverHeads(dim, rngs=rngs)
        self.traj = TrajectoryDecoder(dim + NUM_LAT + NUM_LON, hidden, fut_len, rngs=rngs)

    def __call__(self, g: jax.Array):
        """Decodes all six modes.

        Args:
            g: ``[..., D]`` fused feature.

        Returns:
            ``(lat_logp [..., 3], lon_logp [..., 2], mode_logp [..., 6], raw [..., 6, F, 5])``.
        """
        lat_lp, lon_lp = self.heads(g)
        onehot = jnp.broadcast_to(mode_onehots(), g.shape[:-1] + (NUM_MODES, NUM_LAT + NUM_LON))
        gm = jnp.broadcast_to(g[..., None, :], g.shape[:-1] + (NUM_MODES, g.shape[-1]))
        raw = self.traj(jnp.concatenate([gm, onehot], axis=-1))
        mode_lp = (lat_lp[..., :, None] + lon_lp[..., None, :]).reshape(*g.shape[:-1], NUM_MODES)
        return lat_lp, lon_lp, mode_lp, raw


class SingleModeDecoder(nnx.Module):
    """Ablation Model E: a plain LSTM decoder with one mode and no maneuver heads."""

    num_modes = 1

    def __init__(self, dim: int, hidden: int, fut_len: int, *, rngs: nnx.Rngs):
        self.traj = TrajectoryDecoder(dim, hidden, fut_len, rngs=rngs)

    def __call__(self, g: jax.Array):
        """``g [..., D]`` → ``(None, None, mode_logp [..., 1] = 0, raw [..., 1, F, 5])``."""
        raw = self.traj(g)[..., None, :, :]
        return None, None, jnp.zeros(g.shape[:-1] + (1,), g.dtype), raw
