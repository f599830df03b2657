"""The CDSTraj network as a Flax NNX module, built from its :class:`Architecture`.

Only the architecture is static: the module holds its :class:`Architecture` (sizes, window
lengths, ``Γ``) and nothing else of a run's config. How to sample (the schedule, the sampler,
``K``) is an argument of every call (:mod:`cdstraj_jax.models.cdstraj` is the functional surface
over it; ``docs/architecture.md`` maps the equations to this code).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from cdstraj_jax import diffusion
from cdstraj_jax.config import Config, ModelConfig
from cdstraj_jax.models.attention import GatedAttention, SpatialAttention, TemporalAttention
from cdstraj_jax.models.decoder import ManeuverDecoder, SingleModeDecoder, gaussian_params
from cdstraj_jax.models.denoiser import NoiseEstimator, Omega
from cdstraj_jax.models.encoders import ContextEncoder, TemporalEncoder
from cdstraj_jax.models.geometry import constant_velocity, present_units, unit_spread
from cdstraj_jax.models.outputs import Outputs


@dataclasses.dataclass(frozen=True)
class Architecture:
    """What a compiled program of the network depends on: its sizes, its window lengths, ``Γ``.

    Hashable, so it is static metadata of :class:`~cdstraj_jax.models.cdstraj.Params`. Seeds,
    training keys, splits, schedules and samplers are not part of it: runs that differ only in
    those share one architecture and one compiled program.

    Attributes:
        hist_len: ``H`` history frames.
        fut_len: ``F`` future frames.
        model: the network's sizes and switches (``ModelConfig``).
        num_steps: ``Γ``, the diffusion steps the denoiser was trained over; a schedule
            passed to the network must have as many.
        diffused_neighbours: the nearest this many neighbours are diffused
            (``diffusion.max_neighbours``).
        scale_m: a neighbour's future is diffused as its residual to constant velocity
            divided by this, metres.
        prediction: what the noise estimator outputs (``diffusion.PREDICTIONS``).
        clip_x0: the reverse step's ``x̂_0`` clip (diffusion units), or ``None``.
    """

    hist_len: int
    fut_len: int
    model: ModelConfig
    num_steps: int
    diffused_neighbours: int
    scale_m: float
    prediction: str = "eps"
    clip_x0: float | None = None

    @classmethod
    def of(cls, config: Config) -> Architecture:
        """The architecture of a run's config."""
        dc = config.diffusion
        return cls(
            hist_len=config.data.hist_len,
            fut_len=config.data.fut_len,
            model=config.model,
            num_steps=dc.num_steps,
            diffused_neighbours=dc.max_neighbours,
            scale_m=dc.scale_m,
            prediction=dc.prediction,
            clip_x0=dc.clip_x0,
        )


class CDSTraj(nnx.Module):
    """The whole CDSTraj network (paper Fig. 2) with the ablation switches of ``ModelConfig``.

    Args:
        arch: the architecture (:class:`Architecture`).
        rngs: parameter RNG.
    """

    def __init__(self, arch: Architecture, *, rngs: nnx.Rngs):
        _check(arch)
        self.arch = arch
        m = arch.model
        h, f = arch.hist_len, arch.fut_len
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
        schedule: diffusion.Schedule,
        sampler: diffusion.Sampler,
        num_units: int,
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
        arch = self.arch
        b, n = x["nbr_valid"].shape
        f = arch.fut_len
        m_sel = min(arch.diffused_neighbours, n)
        key_eps, key_units = jax.random.split(key)
        prediction = arch.prediction

        valid_agents = jnp.concatenate([jnp.ones((b, 1), bool), x["nbr_valid"]], axis=1)
        ctx = self.context(x["agents"], x["agent_mask"], valid_agents)[:, 1 : 1 + m_sel]
        # The neighbours are compacted nearest first: the first M are the M nearest.
        first = lambda a: a[:, :m_sel]  # noqa: E731
        sel_valid = first(x["nbr_valid"])
        ctx_sel, cv_sel, ids = ctx, first(x["nbr_cv"]), first(x["nbr_id"])
        scale = arch.scale_m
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
        if arch.clip_x0 is not None:
            eps_fn = diffusion.clip_denoised(eps_fn, schedule, arch.clip_x0)
        prep = nnx.merge(gd, st).prepare(ctx_sel)  # hoisted out of the reverse scan, [B, M, ·]

        # One key per (sample, neighbour): the neighbour's noise follows its id, not its slot.
        sample_keys = jax.random.split(key_units, b)
        keys = jax.vmap(lambda k, i: jax.vmap(lambda j: jax.random.fold_in(k, j))(i))(
            sample_keys, ids.astype(jnp.uint32)
        )

        def units_of(k, p):
            return diffusion.sample(
                eps_fn, schedule, k, (f, 2), num_samples=num_units, context=p, sampler=sampler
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
        m = self.arch.model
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
        schedule: diffusion.Schedule | None,
        sampler: diffusion.Sampler | None,
        num_units: int | None,
        return_units: bool = False,
    ) -> Outputs:
        """The forward pass (see :func:`cdstraj_jax.models.cdstraj.apply`)."""
        arch, m = self.arch, self.arch.model
        x = _inputs(batch, arch, train=train)
        enc = self.encode(x)
        g = enc["u"]
        dif = None
        if m.use_diffusion:
            missing = [
                name
                for name, v in (
                    ("schedule", schedule),
                    ("sampler", sampler),
                    ("num_units", num_units),
                )
                if v is None
            ]
            if missing:
                raise TypeError(
                    f"the diffusion needs {', '.join(missing)}= (a run's defaults: "
                    "models.default_schedule(config), models.default_sampler(config))"
                )
            if schedule.num_steps != arch.num_steps:
                raise ValueError(
                    f"schedule has {schedule.num_steps} steps but the model was built for "
                    f"Γ = {arch.num_steps}"
                )
            dif = self.diffuse(
                x, key, train=train, schedule=schedule, sampler=sampler, num_units=num_units
            )
            g = self.fuse(g, dif)
        lat_lp, lon_lp, mode_lp, raw = self.decoder(g)
        base = x["target_cv"][:, None] if m.residual_to_cv else jnp.zeros_like(raw[..., :2])
        mu, sigma, rho = gaussian_params(raw, base, m.position_scale_m, m.residual_increments)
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


def _check(arch: Architecture) -> None:
    m = arch.model
    if m.use_diffusion:
        if arch.prediction not in diffusion.PREDICTIONS:
            raise ValueError(
                f"diffusion.prediction {arch.prediction!r} is not one of "
                f"{list(diffusion.PREDICTIONS)}"
            )
        if arch.diffused_neighbours < 1:
            raise ValueError("diffusion.max_neighbours must be >= 1")
    if m.max_neighbours < 1:
        raise ValueError("model.max_neighbours must be >= 1")
    if m.context_dim % m.context_heads:
        raise ValueError(
            f"model.context_dim {m.context_dim} is not divisible by "
            f"model.context_heads {m.context_heads}"
        )


def _inputs(batch: dict, arch: Architecture, *, train: bool) -> dict[str, jax.Array]:
    """Masked, scaled, compacted network inputs from a batch.

    Absent entries are zeroed (so nothing they hold is ever read). The neighbour slots are
    reordered nearest first (distance at their last valid history frame; absent slots last,
    ties by slot index) and the first ``model.max_neighbours`` kept: ``C`` compacted
    neighbours, ``slot [B, C]`` says where each came from.
    """
    m = arch.model
    s = m.position_scale_m
    f = arch.fut_len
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
