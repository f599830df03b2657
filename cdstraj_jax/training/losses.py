"""Losses: bivariate-Gaussian NLL (written correctly), maneuver mixture, CE, MSE, ε-loss.

All losses are masked: a future step counts where ``fut_mask`` (or ``nbr_fut_mask``) is True, a
sample where ``sample_mask`` is True (False on the padding of a last batch), a neighbour where
``Outputs.nbr_pred_mask`` is True. Averages are over the valid elements of the whole batch
(``Σ m·x / max(Σ m, 1)``), so a batch with nothing valid gives 0, not NaN.

The NLL of one point under ``N₂(μ, Σ)`` with ``σx, σy > 0``, ``|ρ| < 1`` is::

    −log N₂(y) = log(2π) + log σx + log σy + ½ log(1 − ρ²)
                 + (zx² + zy² − 2ρ zx zy) / (2 (1 − ρ²)),   z = (y − μ) / σ

(the test-time NLL of the CS-LSTM code, copied by STDAN and BAT, gets the sign of the
``log(1 − ρ²)`` term and the constant wrong; this is the exact value, checked against
``scipy.stats.multivariate_normal`` in ``tests/test_losses.py``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from cdstraj_jax.models.decoder import mode_index

LOG_2PI = math.log(2.0 * math.pi)
ONE_MINUS_RHO2_MIN = 1e-6
"""``1 − ρ²`` is clamped from below to this (``|ρ| ≲ 1 − 5·10⁻⁷``): ``tanh`` reaches ±1 in
float32."""
SIGMA_MIN = 1e-6
"""``σ`` is clamped from below to this (metres) inside the logarithm."""


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """``Σ m·x / max(Σ m, 1)`` with ``mask`` broadcast to ``x``."""
    m = jnp.broadcast_to(jnp.asarray(mask, x.dtype), x.shape)
    return jnp.sum(jnp.where(m > 0, x, 0.0)) / jnp.maximum(jnp.sum(m), 1.0)


def _clean(y: jax.Array, mask: jax.Array) -> jax.Array:
    """``y`` with masked points set to 0 (garbage there must not reach a gradient)."""
    return jnp.where(jnp.asarray(mask, bool)[..., None], jnp.asarray(y, jnp.float32), 0.0)


def bivariate_nll(mu: jax.Array, sigma: jax.Array, rho: jax.Array, y: jax.Array) -> jax.Array:
    """Per-point ``−log N₂(y | μ, σ, ρ)`` (nats).

    Args:
        mu: ``[..., 2]`` means.
        sigma: ``[..., 2]`` standard deviations (> 0).
        rho: ``[...]`` correlations in (−1, 1).
        y: ``[..., 2]`` observations.

    Returns:
        ``[...]``.
    """
    sx = jnp.maximum(sigma[..., 0], SIGMA_MIN)
    sy = jnp.maximum(sigma[..., 1], SIGMA_MIN)
    zx = (y[..., 0] - mu[..., 0]) / sx
    zy = (y[..., 1] - mu[..., 1]) / sy
    omr = jnp.maximum(1.0 - rho**2, ONE_MINUS_RHO2_MIN)
    quad = (zx**2 + zy**2 - 2.0 * rho * zx * zy) / (2.0 * omr)
    return LOG_2PI + jnp.log(sx) + jnp.log(sy) + 0.5 * jnp.log(omr) + quad


def trajectory_log_likelihood(mu, sigma, rho, y, mask) -> jax.Array:
    """``Σ_f mask_f log N₂(y_f | μ_f, σ_f, ρ_f)`` over the future steps.

    Args:
        mu: ``[..., F, 2]``; sigma ``[..., F, 2]``; rho ``[..., F]``.
        y: ``[..., F, 2]`` (broadcast against ``mu``, e.g. ``y[:, None]`` over modes).
        mask: ``[..., F]`` bool.

    Returns:
        ``[...]``.
    """
    nll = bivariate_nll(mu, sigma, rho, y)
    return -jnp.sum(jnp.where(mask, nll, 0.0), axis=-1)


def mixture_nll(outputs, fut, fut_mask, sample_mask) -> jax.Array:
    """Trajectory-level mixture NLL ``−log Σ_m P(m) Π_f N₂(y_f | m)``, per valid future step.

    ``logsumexp`` over the modes; the sum over samples is divided by the number of valid
    (sample, step) pairs, so the value is in nats per point like :func:`true_mode_nll`.

    Args:
        outputs: :class:`cdstraj_jax.models.Outputs` (``mode_log_probs [B, M]``, ``mu``,
            ``sigma [B, M, F, 2]``, ``rho [B, M, F]``).
        fut: ``[B, F, 2]`` metres.
        fut_mask: ``[B, F]``.
        sample_mask: ``[B]``.
    """
    mask = jnp.asarray(fut_mask, bool) & jnp.asarray(sample_mask, bool)[:, None]
    fut = _clean(fut, mask)
    ll = trajectory_log_likelihood(
        outputs.mu, outputs.sigma, outputs.rho, fut[:, None], mask[:, None]
    )  # [B, M]
    nll = -jax.nn.logsumexp(outputs.mode_log_probs + ll, axis=-1)  # [B]
    valid = jnp.any(mask, axis=-1)
    return jnp.sum(jnp.where(valid, nll, 0.0)) / jnp.maximum(jnp.sum(mask), 1)


def marginal_nll_per_step(outputs, fut, fut_mask, sample_mask) -> jax.Array:
    """``[F]``: the NLL of each horizon under the marginal mixture ``Σ_m P(m) N₂(y_f | m)``.

    The per-horizon NLL of the CS-LSTM evaluation protocol, with the correct density; the
    marginal of a mixture of independent-per-step trajectories at one step is the mixture of
    that step's Gaussians with the same weights. Averaged over the valid samples at each step
    (0 where none is valid).
    """
    mask = jnp.asarray(fut_mask, bool) & jnp.asarray(sample_mask, bool)[:, None]
    fut = _clean(fut, mask)
    lp = -bivariate_nll(outputs.mu, outputs.sigma, outputs.rho, fut[:, None])  # [B, M, F]
    nll = -jax.nn.logsumexp(outputs.mode_log_probs[..., None] + lp, axis=1)  # [B, F]
    return jnp.sum(jnp.where(mask, nll, 0.0), axis=0) / jnp.maximum(jnp.sum(mask, axis=0), 1)


def true_mode(outputs, lat, lon) -> jax.Array:
    """``[B]`` index of the mode of the true maneuver (0 for the single-mode decoder)."""
    if outputs.mode_log_probs.shape[-1] == 1:
        return jnp.zeros(jnp.shape(lat), jnp.int32)
    return mode_index(lat, lon)


def _pick(a: jax.Array, mode: jax.Array) -> jax.Array:
    idx = mode.reshape(mode.shape + (1,) * (a.ndim - 1))
    return jnp.take_along_axis(a, idx, axis=1)[:, 0]


def true_mode_nll(outputs, fut, fut_mask, sample_mask, lat, lon) -> jax.Array:
    """NLL of the true maneuver's mode, per valid point (CS-LSTM's training loss).

    Args:
        outputs: model outputs.
        fut: ``[B, F, 2]``; fut_mask ``[B, F]``; sample_mask ``[B]``.
        lat: ``[B]`` lateral maneuver; lon ``[B]`` longitudinal maneuver.
    """
    m = true_mode(outputs, lat, lon)
    mask = jnp.asarray(fut_mask, bool) & jnp.asarray(sample_mask, bool)[:, None]
    fut = _clean(fut, mask)
    nll = bivariate_nll(_pick(outputs.mu, m), _pick(outputs.sigma, m), _pick(outputs.rho, m), fut)
    return masked_mean(nll, mask)


def masked_mse(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean squared Euclidean error ``‖pred − target‖²`` over valid points.

    Args:
        pred: ``[..., 2]``; target ``[..., 2]``.
        mask: ``[...]``.
    """
    target = _clean(target, mask)
    return masked_mean(jnp.sum(jnp.square(pred - target), axis=-1), mask)


def true_mode_mse(outputs, fut, fut_mask, sample_mask, lat, lon) -> jax.Array:
    """:func:`masked_mse` of the true maneuver's mean trajectory (m²)."""
    m = true_mode(outputs, lat, lon)
    mask = jnp.asarray(fut_mask, bool) & jnp.asarray(sample_mask, bool)[:, None]
    return masked_mse(_pick(outputs.mu, m), fut, mask)


def maneuver_cross_entropy(outputs, lat, lon, sample_mask) -> jax.Array:
    """``−log P_lat(lat) − log P_lon(lon)`` averaged over valid samples (0 without heads)."""
    if outputs.lat_log_probs is None:
        return jnp.zeros(())
    lat = jnp.asarray(lat, jnp.int32)[:, None]
    lon = jnp.asarray(lon, jnp.int32)[:, None]
    ce = -jnp.take_along_axis(outputs.lat_log_probs, lat, axis=-1)[:, 0]
    ce = ce - jnp.take_along_axis(outputs.lon_log_probs, lon, axis=-1)[:, 0]
    return masked_mean(ce, sample_mask)


def neighbour_mse(outputs, nbr_fut, nbr_fut_mask, sample_mask, scale_m: float = 1.0) -> jax.Array:
    """``‖(Ŷ_i − Y_i)/s‖²`` over the diffused neighbours' valid future points (trains ``Ω``).

    Args:
        outputs: model outputs (``nbr_pred [B, N, F, 2]``, ``nbr_pred_mask [B, N]``).
        nbr_fut: ``[B, N, F, 2]`` metres; nbr_fut_mask ``[B, N, F]``; sample_mask ``[B]``.
        scale_m: ``s``; 1 gives m² like :func:`true_mode_mse`.
    """
    if outputs.nbr_pred is None:
        return jnp.zeros(())
    mask = (
        jnp.asarray(nbr_fut_mask, bool)
        & outputs.nbr_pred_mask[..., None]
        & jnp.asarray(sample_mask, bool)[:, None, None]
    )
    return masked_mse(outputs.nbr_pred / scale_m, jnp.asarray(nbr_fut) / scale_m, mask)


def _targets(batch: dict):
    """``(fut, fut_mask, sample_mask, lat, lon)`` of a batch (``sample_mask``: all if absent)."""
    fut = jnp.asarray(batch["fut"], jnp.float32)
    fut_mask = jnp.asarray(batch["fut_mask"], bool)
    sm = batch.get("sample_mask")
    sample_mask = jnp.ones(fut.shape[0], bool) if sm is None else jnp.asarray(sm, bool)
    return fut, fut_mask, sample_mask, batch["lat_maneuver"], batch["lon_maneuver"]


def stage_trajectory_loss(nll_stage: jax.Array, outputs, batch: dict) -> jax.Array:
    """The training stage's trajectory loss with the stage traced: the true maneuver's mode's
    NLL (nats per point) where ``nll_stage``, else its MSE (m²).

    ``lax.cond`` runs, and differentiates, only the stage's branch: the other term's gradient
    never enters the step, so an MSE-stage NLL of a near-zero σ cannot turn it into 0 · ∞.

    Args:
        nll_stage: ``[]`` bool, traced.
        outputs, batch: as for :func:`loss_terms`.
    """
    fut, fut_mask, sample_mask, lat, lon = _targets(batch)
    return jax.lax.cond(
        nll_stage,
        lambda o: true_mode_nll(o, fut, fut_mask, sample_mask, lat, lon),
        lambda o: true_mode_mse(o, fut, fut_mask, sample_mask, lat, lon),
        outputs,
    )


def loss_terms(outputs, batch: dict) -> dict[str, jax.Array]:
    """Every scalar training term (unweighted), each a masked mean over the batch.

    Args:
        outputs: ``apply(..., train=True)``'s outputs. Their ``eps_loss`` was computed there
            with the diffusion core's :func:`cdstraj_jax.diffusion.eps_loss` on the true
            neighbour futures (masked by ``nbr_fut_mask``, the diffused neighbours and
            ``sample_mask``), since it needs the network's context encoder and noise estimator.
        batch: ``fut``, ``fut_mask``, ``lat_maneuver``, ``lon_maneuver``, optional
            ``sample_mask``, and ``nbr_fut``, ``nbr_fut_mask`` for ``nbr_mse``.

    Returns:
        ``nll`` (true maneuver's mode, nats per point), ``nll_mixture`` (nats per point),
        ``mse`` (true mode, m²); where the network has them: ``maneuver_ce`` (nats),
        ``eps`` (ε-loss), ``nbr_mse`` (``Ω``'s neighbour futures, m²).
    """
    fut, fut_mask, sample_mask, lat, lon = _targets(batch)
    terms = {
        "nll": true_mode_nll(outputs, fut, fut_mask, sample_mask, lat, lon),
        "nll_mixture": mixture_nll(outputs, fut, fut_mask, sample_mask),
        "mse": true_mode_mse(outputs, fut, fut_mask, sample_mask, lat, lon),
    }
    if outputs.lat_log_probs is not None:
        terms["maneuver_ce"] = maneuver_cross_entropy(outputs, lat, lon, sample_mask)
    if outputs.eps_loss is not None:
        terms["eps"] = outputs.eps_loss
    if outputs.nbr_pred is not None and "nbr_fut" in batch:
        terms["nbr_mse"] = neighbour_mse(
            outputs, batch["nbr_fut"], batch["nbr_fut_mask"], sample_mask
        )
    return terms


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of :func:`total_loss`'s terms (keys of :func:`loss_terms`).

    Attributes:
        nll: weight of ``nll`` (the true maneuver's mode; CS-LSTM/STDAN's training loss).
        nll_mixture: weight of ``nll_mixture``.
        mse: weight of ``mse`` (CS-LSTM pre-trains with it).
        maneuver_ce: weight of ``maneuver_ce``.
        eps: weight of ``eps``.
        nbr_mse: weight of ``nbr_mse`` (m²; 0.04 = 1/(5 m)², the diffusion's scale).
    """

    nll: float = 1.0
    nll_mixture: float = 0.0
    mse: float = 0.0
    maneuver_ce: float = 1.0
    eps: float = 1.0
    nbr_mse: float = 0.04


def total_loss(outputs, batch: dict, weights: LossWeights = LossWeights()):
    """``Σ w_k · term_k`` over :func:`loss_terms`; returns ``(loss, terms)``."""
    terms = loss_terms(outputs, batch)
    w = dataclasses.asdict(weights)
    loss = sum(w[k] * v for k, v in terms.items())
    return loss, terms
