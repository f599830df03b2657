"""The CDSTraj network and its functional surface: ``init``, ``apply``, ``predict``, ``Outputs``.

The network is a Flax NNX module (:class:`CDSTraj`); the surface is functional. ``init`` builds
the module once and splits it into its parameter state, which :class:`Params` carries together
with the (static) configuration; ``apply`` and ``predict`` merge that state into a module
inside whatever transformation runs them (``jit``, ``grad``, ``vmap``) and are pure functions
of ``(params, batch, key)``. See ``docs/architecture.md`` ("Model") for the equations.

Data flow for one batch (``B`` samples, ``N`` neighbour slots, ``H`` history, ``F`` future
steps; positions in metres in the target's frame, divided by ``position_scale_m`` inside)::

    hist, nbr_hist ─ TemporalEncoder (eq. 1) ─ H_0 [B,H,D], H̄ [B,N,H,D]
                   ─ SpatialAttention (eq. 2) ─ S [B,H,D]
                   ─ TemporalAttention, ST fusion (eq. 3) ─ U [B,H,D] ─ u = U[:, -1]
    hist, nbr_hist ─ ContextEncoder ─ C_encoder [B,1+N,d]
                   ─ the M nearest neighbours: K units by reverse diffusion with ε_θ (eq. 4)
                   ─ Ω ─ Ŷ_i [B,M,F,2], spread over the K units [B,M,F,2]
    (u, Ŷ_i, spread) ─ confidence feature fusion ─ g [B,D]
    g ─ maneuver heads, LSTM decoder (eq. 5) ─ P(lat), P(lon), 6 × F bivariate Gaussians
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cdstraj_jax import diffusion
from cdstraj_jax.config import Config
from cdstraj_jax.errors import InputError
from cdstraj_jax.models.attention import GatedAttention, SpatialAttention, TemporalAttention
from cdstraj_jax.models.decoder import ManeuverDecoder, SingleModeDecoder, gaussian_params
from cdstraj_jax.models.denoiser import NoiseEstimator, Omega
from cdstraj_jax.models.encoders import ContextEncoder, TemporalEncoder

INFERENCE_KEYS = ("hist", "hist_mask", "nbr_hist", "nbr_hist_mask", "nbr_id")
"""Batch arrays the network reads at inference."""
TRAIN_KEYS = INFERENCE_KEYS + ("nbr_fut", "nbr_fut_mask", "sample_mask")
"""Batch arrays the network reads in training (the ε-loss needs the neighbours' futures)."""
LOSS_KEYS = ("fut", "fut_mask", "lat_maneuver", "lon_maneuver")
"""Further batch arrays the losses read."""

TRACE_COUNTS = {"predict": 0}
"""How often :func:`predict`'s jitted body was traced (a test proves no recompile)."""


# --------------------------------------------------------------------------------------------
# Outputs and parameters.
# --------------------------------------------------------------------------------------------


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


@functools.partial(jax.tree_util.register_dataclass, data_fields=["state"], meta_fields=["config"])
@dataclasses.dataclass(frozen=True)
class Params:
    """The network's parameters: an ``nnx.State`` PyTree plus the static configuration.

    A PyTree whose leaves are the parameter arrays (``optax`` updates it, ``jax.grad``
    differentiates it); ``config`` is static metadata, so a jitted function of ``Params``
    recompiles only for another configuration.

    Attributes:
        state: the ``nnx.Param`` state of :class:`CDSTraj`.
        config: the configuration it was built with.
    """

    state: Any
    config: Config


# --------------------------------------------------------------------------------------------
# Geometry helpers.
# --------------------------------------------------------------------------------------------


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
    units = jnp.zeros((p, num_units, *shape), dtype).at[order].set(buf[:p])
    return jnp.where(flat_valid.reshape(p, *(1,) * (1 + len(shape))), units, 0.0).reshape(
        b, m, num_units, *shape
    )


def make_schedule(config: Config) -> diffusion.Schedule:
    """The diffusion schedule of ``config.diffusion``."""
    dc = config.diffusion
    kw = {} if dc.schedule == "cosine" else {"beta_start": dc.beta_start, "beta_end": dc.beta_end}
    return diffusion.make_schedule(dc.schedule, dc.num_steps, **kw)


# --------------------------------------------------------------------------------------------
# The network.
# --------------------------------------------------------------------------------------------


class CDSTraj(nnx.Module):
    """The whole CDSTraj network (paper Fig. 2) with the ablation switches of ``ModelConfig``.

    Args:
        config: the configuration (``data`` for the lengths, ``model``, ``diffusion``).
        rngs: parameter RNG.
    """

    def __init__(self, config: Config, *, rngs: nnx.Rngs):
        _check(config)
        self.config = config
        m, d = config.model, config.data
        h, f = d.hist_len, d.fut_len
        dim = m.encoder_dim
        self.temporal = TemporalEncoder(
            m.embed_dim,
            dim,
            leaky_slope=m.leaky_slope,
            use_lstm=m.use_temporal_encoder,
            rngs=rngs,
        )
        if m.use_spatial_encoder:
            self.spatial = SpatialAttention(dim, m.num_heads, m.head_dim, rngs=rngs)
        if m.use_st_fusion:
            self.st_fusion = TemporalAttention(dim, m.num_heads, m.head_dim, rngs=rngs)
        if m.use_diffusion:
            self.context = ContextEncoder(
                h, m.context_dim, m.context_layers, m.context_heads, m.context_ffn_dim, rngs=rngs
            )
            self.denoiser = NoiseEstimator(
                f, m.context_dim, tuple(m.denoiser_hidden), m.time_embed_dim, rngs=rngs
            )
            self.omega = Omega(f, m.omega_dim, rngs=rngs)
            self.conf_in = nnx.Linear(4 * f, dim, rngs=rngs)
            self.conf_out = nnx.Linear(dim, dim, rngs=rngs)
            self.conf_fusion = GatedAttention(dim, dim, m.num_heads, m.head_dim, rngs=rngs)
        dec = ManeuverDecoder if m.use_maneuver_decoder else SingleModeDecoder
        self.decoder = dec(dim, m.decoder_dim, f, rngs=rngs)

    # -- pieces ---------------------------------------------------------------------------

    def encode(self, x: dict[str, jax.Array]) -> dict[str, jax.Array]:
        """Eqs. 1–3: the target's interaction-aware history feature ``u = U_{T_p}``.

        Args:
            x: :func:`_inputs` of the batch.

        Returns:
            ``{"u": [B, D], "U": [B, H, D]}``.
        """
        enc = self.temporal(x["agents"], x["agent_mask"])  # [B, 1+N, H, D]
        h0, hn = enc[:, 0], enc[:, 1:]
        s = self.spatial(h0, hn, x["nbr_step_mask"]) if hasattr(self, "spatial") else h0
        u = self.st_fusion(s) if hasattr(self, "st_fusion") else s
        return {"u": u[:, -1], "U": u}

    def diffuse(
        self,
        x: dict[str, jax.Array],
        key: jax.Array,
        *,
        train: bool,
        num_units: int,
        method: str,
        num_inference_steps: int | None,
        eta: float,
    ) -> dict[str, jax.Array]:
        """The characterized diffusion (eq. 4) of the ``M`` nearest neighbours' futures.

        In training the denoising loss (ε-, x₀- or v-target, ``diffusion.prediction``) is
        computed on the true futures, and the units are sampled with the denoiser and its
        context under ``stop_gradient`` (the denoising loss alone trains them), so ``Ω`` and
        the fusion learn from exactly the kind of units they get at inference.

        Returns:
            ``sel_valid [B, M]`` (the first ``M`` compacted neighbours),
            ``pred [B, M, F, 2]`` (metres), ``spread [B, M, F, 2]`` (metres),
            ``units [B, M, K, F, 2]`` (metres),
            ``pred_scaled`` and ``spread_scaled`` (diffusion units), and ``eps_loss`` (train).
        """
        cfg, dc = self.config, self.config.diffusion
        b, n = x["nbr_valid"].shape
        f = cfg.data.fut_len
        m_sel = min(dc.max_neighbours, n)
        key_eps, key_units = jax.random.split(key)
        schedule = make_schedule(cfg)
        prediction = dc.prediction or "eps"

        valid_agents = jnp.concatenate([jnp.ones((b, 1), bool), x["nbr_valid"]], axis=1)
        ctx = self.context(x["agents"], x["agent_mask"], valid_agents)[:, 1 : 1 + m_sel]
        # The neighbours are compacted nearest first: the first M are the M nearest.
        first = lambda a: a[:, :m_sel]  # noqa: E731
        sel_valid = first(x["nbr_valid"])
        ctx_sel, cv_sel, ids = ctx, first(x["nbr_cv"]), first(x["nbr_id"])
        scale = dc.scale_m
        out = {"sel_valid": sel_valid}

        if train:
            fut_mask = first(x["nbr_fut_mask"]) & sel_valid[..., None]
            fut_mask = fut_mask & x["sample_mask"][:, None, None]
            x0 = jnp.where(fut_mask[..., None], (first(x["nbr_fut"]) - cv_sel) / scale, 0.0)
            prep = self.denoiser.prepare(ctx_sel.reshape(b * m_sel, -1))
            out["eps_loss"] = diffusion.denoising_loss(
                lambda xt, t, p: self.denoiser(xt, t, p),
                schedule,
                x0.reshape(b * m_sel, f, 2),
                key_eps,
                prediction=prediction,
                context=prep,
                mask=fut_mask.reshape(b * m_sel, f),
            )
        gd, st = nnx.split(self.denoiser)
        if train:
            st = jax.lax.stop_gradient(st)
            ctx_sel = jax.lax.stop_gradient(ctx_sel)
        # eps_fn as a PyTree (static graph, traced state): the sampler's jit cache hits.
        eps_fn = diffusion.as_eps(jax.tree_util.Partial(_DenoiserFn(gd), st), schedule, prediction)
        if dc.clip_x0 is not None:
            eps_fn = diffusion.clip_denoised(eps_fn, schedule, dc.clip_x0)
        prep = nnx.merge(gd, st).prepare(ctx_sel)  # hoisted out of the reverse scan, [B, M, ·]

        # One key per (sample, neighbour): the neighbour's noise follows its id, not its slot.
        sample_keys = jax.random.split(key_units, b)
        keys = jax.vmap(lambda k, i: jax.vmap(lambda j: jax.random.fold_in(k, j))(i))(
            sample_keys, ids.astype(jnp.uint32)
        )

        def units_of(k, p):
            return diffusion.sample(
                eps_fn,
                schedule,
                k,
                (f, 2),
                num_samples=num_units,
                context=p,
                method=method,
                num_inference_steps=num_inference_steps,
                timestep_spacing=dc.timestep_spacing or "trailing",
                eta=eta,
            )

        units = present_units(units_of, keys, prep, sel_valid, num_units, (f, 2))
        pred_scaled = self.omega(units)  # Ω: [B, M, F, 2]
        spread_scaled = unit_spread(units, axis=2)
        keep = sel_valid[..., None, None]
        out["pred_scaled"] = jnp.where(keep, pred_scaled, 0.0)
        out["spread_scaled"] = jnp.where(keep, spread_scaled, 0.0)
        out["pred"] = jnp.where(keep, cv_sel + scale * pred_scaled, 0.0)
        out["spread"] = scale * out["spread_scaled"]
        out["units"] = jnp.where(keep[:, :, None], cv_sel[:, :, None] + scale * units, 0.0)
        return out

    def fuse(self, u: jax.Array, dif: dict[str, jax.Array]) -> jax.Array:
        """Confidence feature fusion ``Φ``: ``g = LayerNorm(u + G(u ← {e_i}))``.

        ``e_i = FC(LeakyReLU(FC([Ŷ_i / s, log(spread_i + 0.01)])))`` encodes each diffused
        neighbour's predicted future with its spread over the K units (the confidence), and the
        target's feature ``u`` attends to them with the gated attention of the encoders.

        Args:
            u: ``[B, D]``.
            dif: :meth:`diffuse`'s outputs.

        Returns:
            ``g [B, D]``.
        """
        m = self.config.model
        b, n_sel = dif["sel_valid"].shape
        feat = jnp.concatenate(
            [
                (dif["pred"] / m.position_scale_m).reshape(b, n_sel, -1),
                jnp.log(dif["spread_scaled"] + 0.01).reshape(b, n_sel, -1),
            ],
            axis=-1,
        )
        e = self.conf_out(jax.nn.leaky_relu(self.conf_in(feat), m.leaky_slope))
        return self.conf_fusion(u[:, None, :], e, dif["sel_valid"][:, None, :])[:, 0]

    def __call__(
        self,
        batch: dict[str, jax.Array],
        key: jax.Array,
        *,
        train: bool,
        num_units: int | None = None,
        method: str | None = None,
        num_inference_steps: int | None = None,
        eta: float | None = None,
        return_units: bool = False,
    ) -> Outputs:
        """The forward pass (see :func:`apply`)."""
        cfg, m, dc = self.config, self.config.model, self.config.diffusion
        x = _inputs(batch, cfg, train=train)
        enc = self.encode(x)
        g = enc["u"]
        dif = None
        if m.use_diffusion:
            k = (dc.train_units if train else dc.num_units) if num_units is None else num_units
            dif = self.diffuse(
                x,
                key,
                train=train,
                num_units=k,
                method=dc.sampler if method is None else method,
                num_inference_steps=(
                    dc.sampler_steps if num_inference_steps is None else num_inference_steps
                ),
                eta=dc.eta if eta is None else eta,
            )
            g = self.fuse(g, dif)
        lat_lp, lon_lp, mode_lp, raw = self.decoder(g)
        base = x["target_cv"][:, None] if m.residual_to_cv else jnp.zeros_like(raw[..., :2])
        mu, sigma, rho = gaussian_params(raw, base, m.position_scale_m)
        outs = dict(
            mode_log_probs=mode_lp,
            lat_log_probs=lat_lp,
            lon_log_probs=lon_lp,
            mu=mu,
            sigma=sigma,
            rho=rho,
        )
        if dif is not None:
            b, n = x["nbr_valid"].shape[0], x["num_slots"]
            rows = jnp.arange(b)[:, None]
            sel = x["slot"][:, : dif["sel_valid"].shape[1]]
            scatter = lambda v: jnp.zeros((b, n) + v.shape[2:], v.dtype).at[rows, sel].set(v)  # noqa: E731
            outs.update(
                nbr_pred=scatter(dif["pred"]),
                nbr_pred_mask=scatter(dif["sel_valid"]),
                nbr_spread=scatter(dif["spread"]),
                nbr_units=scatter(dif["units"]) if return_units else None,
                eps_loss=dif.get("eps_loss"),
            )
        return Outputs(**outs)


@dataclasses.dataclass(frozen=True)
class _DenoiserFn:
    """``ε_θ(x_t, t, prepared)`` from the denoiser's (static, hashable) graph and its state."""

    graphdef: Any

    def __call__(self, state, x_t, t, prepared):
        return nnx.merge(self.graphdef, state)(x_t, t, prepared)


def _check(config: Config) -> None:
    dc, m = config.diffusion, config.model
    if m.use_diffusion:
        if dc.sampler not in diffusion.SAMPLERS:
            raise InputError(
                None, f"diffusion.sampler {dc.sampler!r} is not one of {sorted(diffusion.SAMPLERS)}"
            )
        if dc.timestep_spacing not in (None, *diffusion.TIMESTEP_SPACINGS):
            raise InputError(
                None,
                f"diffusion.timestep_spacing {dc.timestep_spacing!r} is not one of "
                f"{list(diffusion.TIMESTEP_SPACINGS)} (or null: trailing)",
            )
        if dc.prediction not in (None, *diffusion.PREDICTIONS):
            raise InputError(
                None,
                f"diffusion.prediction {dc.prediction!r} is not one of "
                f"{list(diffusion.PREDICTIONS)} (or null: eps)",
            )
        if dc.train_units < 2 or dc.num_units < 1:
            raise InputError(
                None,
                "diffusion.train_units must be >= 2 (their spread is a "
                "feature) and diffusion.num_units >= 1",
            )
        if dc.max_neighbours < 1:
            raise InputError(None, "diffusion.max_neighbours must be >= 1")
    if m.max_neighbours < 1:
        raise InputError(None, "model.max_neighbours must be >= 1")
    if m.context_dim % m.context_heads:
        raise InputError(
            None,
            f"model.context_dim {m.context_dim} is not divisible by "
            f"model.context_heads {m.context_heads}",
        )


def _inputs(batch: dict, config: Config, *, train: bool) -> dict[str, jax.Array]:
    """Masked, scaled, compacted network inputs from a batch.

    Absent entries are zeroed (so nothing they hold is ever read). The neighbour slots are
    reordered nearest first (distance at their last valid history frame; absent slots last,
    ties by slot index) and the first ``model.max_neighbours`` kept: ``C`` compacted
    neighbours, ``slot [B, C]`` says where each came from.
    """
    m = config.model
    s = m.position_scale_m
    f = config.data.fut_len
    hist_mask = jnp.asarray(batch["hist_mask"], bool)
    hist = jnp.where(hist_mask[..., None], jnp.asarray(batch["hist"], jnp.float32), 0.0)
    nbr_id = jnp.asarray(batch["nbr_id"])
    nbr_step = jnp.asarray(batch["nbr_hist_mask"], bool)
    nbr_valid = (nbr_id >= 0) & jnp.any(nbr_step, axis=-1)
    nbr_step = nbr_step & nbr_valid[..., None]
    nbr_hist = jnp.where(nbr_step[..., None], jnp.asarray(batch["nbr_hist"], jnp.float32), 0.0)
    last = jnp.max(jnp.where(nbr_step, jnp.arange(nbr_step.shape[-1]), 0), axis=-1)
    nbr_last = jnp.take_along_axis(nbr_hist, last[..., None, None], axis=-2)[..., 0, :]
    dist = jnp.where(nbr_valid, jnp.linalg.norm(nbr_last, axis=-1), jnp.inf)
    slot = jnp.argsort(dist, axis=-1, stable=True)[:, : min(m.max_neighbours, dist.shape[1])]

    def take(a):
        return jnp.take_along_axis(a, slot.reshape(slot.shape + (1,) * (a.ndim - 2)), axis=1)

    nbr_valid, nbr_step, nbr_hist = take(nbr_valid), take(nbr_step), take(nbr_hist)
    agents = jnp.concatenate([hist[:, None], nbr_hist], axis=1) / s
    agent_mask = jnp.concatenate([hist_mask[:, None], nbr_step], axis=1)
    x = {
        "slot": slot,
        "num_slots": dist.shape[1],
        "agents": agents,
        "agent_mask": agent_mask,
        "nbr_step_mask": nbr_step,
        "nbr_valid": nbr_valid,
        "nbr_id": jnp.where(nbr_valid, take(nbr_id), -1).astype(jnp.int32),
        "nbr_cv": constant_velocity(nbr_hist, nbr_step, f, m.cv_lookback_frames),
        "target_cv": constant_velocity(hist, hist_mask, f, m.cv_lookback_frames),
    }
    if train:
        fm = take(jnp.asarray(batch["nbr_fut_mask"], bool)) & nbr_valid[..., None]
        x["nbr_fut_mask"] = fm
        nf = take(jnp.asarray(batch["nbr_fut"], jnp.float32))
        x["nbr_fut"] = jnp.where(fm[..., None], nf, 0.0)
        sm = batch.get("sample_mask")
        x["sample_mask"] = jnp.ones(hist.shape[0], bool) if sm is None else jnp.asarray(sm, bool)
    return x


# --------------------------------------------------------------------------------------------
# The functional surface.
# --------------------------------------------------------------------------------------------


def build(key: jax.Array, config: Config) -> CDSTraj:
    """The NNX module itself, for NNX-style use (``nnx.split`` it to get :class:`Params`)."""
    return CDSTraj(config, rngs=nnx.Rngs(params=key))


@functools.lru_cache(maxsize=64)
def graphdef(config: Config) -> nnx.GraphDef:
    """The (static) NNX graph definition of :class:`CDSTraj` for ``config`` (no allocation)."""
    abstract = nnx.eval_shape(lambda: CDSTraj(config, rngs=nnx.Rngs(params=0)))
    gd, _ = nnx.split(abstract)
    return gd


def init(key: jax.Array, config: Config) -> Params:
    """Initial parameters.

    Args:
        key: a PRNG key (``jax.random.key``).
        config: the configuration.

    Returns:
        :class:`Params`. ``jax.eval_shape(lambda k: init(k, config), key)`` gives their shapes
        without allocating.
    """
    _, state = nnx.split(build(key, config))
    return Params(state=state, config=config)


def param_count(params: Params) -> int:
    """Total number of parameter scalars (works on ``jax.eval_shape`` outputs too)."""
    return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(params)))


def module(params: Params) -> CDSTraj:
    """The NNX module holding ``params`` (for use inside a transformation)."""
    return nnx.merge(graphdef(params.config), params.state)


def model_inputs(batch: dict, *, train: bool = False) -> dict[str, jax.Array]:
    """The arrays of a (numpy) batch the network reads, as JAX arrays (drops strings etc.)."""
    keys = TRAIN_KEYS if train else INFERENCE_KEYS
    missing = [k for k in keys if k not in batch and k != "sample_mask"]
    if missing:
        raise InputError(None, f"batch lacks {missing} (needed {'in training' if train else ''})")
    return {k: jnp.asarray(batch[k]) for k in keys if k in batch}


def apply(
    params: Params,
    batch: dict,
    *,
    key: jax.Array,
    train: bool,
    num_samples: int | None = None,
    method: str | None = None,
    num_inference_steps: int | None = None,
    eta: float | None = None,
    return_units: bool = False,
) -> Outputs:
    """Runs the network: a pure function of ``(params, batch, key)``.

    Args:
        params: from :func:`init`.
        batch: a batch dict (``SampleDataset.batches``); reads :data:`INFERENCE_KEYS`, and
            :data:`TRAIN_KEYS` when ``train``.
        key: PRNG key for the diffusion (split into the ε-loss key and the units' key).
        train: the training path (ε-loss on the true neighbour futures, ``train_units``
            units) or inference (``num_units`` units).
        num_samples: ``K`` units per neighbour; None: ``diffusion.train_units`` in training,
            ``diffusion.num_units`` otherwise.
        method: reverse sampler (``"ddim"``, ``"ddpm"``, …); None: ``diffusion.sampler``.
        num_inference_steps: reverse steps; None: ``diffusion.sampler_steps``. (To visit all
            ``Γ`` steps pass ``diffusion.num_steps``.)
        eta: DDIM η; None: ``diffusion.eta``.
        return_units: also return the K units (``Outputs.nbr_units``).

    Returns:
        :class:`Outputs`.
    """
    return module(params)(
        batch,
        key,
        train=train,
        num_units=num_samples,
        method=method,
        num_inference_steps=num_inference_steps,
        eta=eta,
        return_units=return_units,
    )


@functools.partial(
    jax.jit,
    static_argnames=("num_samples", "method", "num_inference_steps", "eta", "return_units"),
)
def _predict(params, batch, key, *, num_samples, method, num_inference_steps, eta, return_units):
    TRACE_COUNTS["predict"] += 1
    return apply(
        params,
        batch,
        key=key,
        train=False,
        num_samples=num_samples,
        method=method,
        num_inference_steps=num_inference_steps,
        eta=eta,
        return_units=return_units,
    )


def predict(
    params: Params,
    batch: dict,
    key: jax.Array,
    *,
    num_samples: int | None = None,
    method: str | None = None,
    num_inference_steps: int | None = None,
    eta: float | None = None,
    return_units: bool = False,
) -> Outputs:
    """Jitted inference (``apply(train=False)``): ``K`` units per neighbour, the 6 modes.

    Compiled once per configuration, batch shape and static argument set; a second batch of
    the same shape reuses the compilation. Arguments as :func:`apply`.
    """
    return _predict(
        params,
        model_inputs(batch),
        key,
        num_samples=num_samples,
        method=method,
        num_inference_steps=num_inference_steps,
        eta=None if eta is None else float(eta),
        return_units=return_units,
    )
