"""The whole CDSTraj network in PyTorch: :class:`TorchCDSTraj` (full model only)."""

from __future__ import annotations

import math

import numpy as np

from torch_peer._torch import F, nn, torch
from torch_peer.layers import (
    ContextEncoder,
    GatedAttention,
    MaskedLSTM,
    NoiseEstimator,
    Omega,
    _merged_bias_lstm,
    check_supported,
    constant_velocity,
    schedule_arrays,
    sinusoidal,
    step_coeffs,
)

NUM_LAT, NUM_LON = 3, 2


class TorchCDSTraj(nn.Module):
    """The whole CDSTraj network (``cdstraj_jax.models.network.CDSTraj``, full model).

    Args:
        cfg: a ``cdstraj_jax.config.Config``.
    """

    def __init__(self, cfg):
        super().__init__()
        check_supported(cfg)
        self.cfg = cfg
        m, d, dc = cfg.model, cfg.data, cfg.diffusion
        dim, f = m.encoder_dim, d.fut_len
        self.embed = nn.Linear(2, m.embed_dim)
        self.enc_lstm = MaskedLSTM(m.embed_dim, dim)
        self.spatial = GatedAttention(dim, dim, m.num_heads, m.head_dim)
        self.st_fusion = GatedAttention(dim, dim, m.num_heads, m.head_dim)
        self.context = ContextEncoder(
            d.hist_len, m.context_dim, m.context_layers, m.context_heads, m.context_ffn_dim
        )
        self.denoiser = NoiseEstimator(f, m.context_dim, m.denoiser_hidden, m.time_embed_dim)
        self.omega = Omega(f, m.omega_dim)
        self.conf_in = nn.Linear(4 * f, dim)
        self.conf_out = nn.Linear(dim, dim)
        self.conf_fusion = GatedAttention(dim, dim, m.num_heads, m.head_dim)
        self.lat = nn.Linear(dim, NUM_LAT)
        self.lon = nn.Linear(dim, NUM_LON)
        self.dec_lstm = _merged_bias_lstm(dim + NUM_LAT + NUM_LON, m.decoder_dim)
        self.dec_out = nn.Linear(m.decoder_dim, 5)
        s = schedule_arrays(cfg)
        self.register_buffer("sqrt_ab", torch.from_numpy(s["sqrt_ab"]), persistent=False)
        self.register_buffer("sqrt_1mab", torch.from_numpy(s["sqrt_1mab"]), persistent=False)
        temb = sinusoidal(np.arange(dc.num_steps) + 1, m.time_embed_dim)  # e(δ), δ = t + 1
        self.register_buffer("temb", torch.from_numpy(temb), persistent=False)
        lat = np.repeat(np.eye(NUM_LAT), NUM_LON, axis=0)
        lon = np.tile(np.eye(NUM_LON), (NUM_LAT, 1))
        onehots = np.concatenate([lat, lon], axis=-1).astype(np.float32)
        self.register_buffer("onehots", torch.from_numpy(onehots), persistent=False)
        # The pieces torch.compile replaces (compile_parts); the loop over steps stays Python.
        self._prepare = self.prepare
        self._step = self.reverse_step
        self._eps_loss = self.eps_loss
        self._head = self.head

    # -- pieces -----------------------------------------------------------------------------

    def prepare(self, hist, hist_mask, nbr_hist, nbr_hist_mask, nbr_id):
        """``network._inputs`` (masking, nearest-first compaction), eqs. 1–3, the context
        encoder.

        Returns ``(u [B, D], ctx_sel [B, M, c], slot [B, C], nbr_valid [B, C], cv [B, C, F, 2],
        target_cv [B, F, 2])``.
        """
        m, f = self.cfg.model, self.cfg.data.fut_len
        s = m.position_scale_m
        hist = torch.where(hist_mask[..., None], hist, 0.0)
        nbr_valid = (nbr_id >= 0) & nbr_hist_mask.any(-1)
        nbr_step = nbr_hist_mask & nbr_valid[..., None]
        nbr_hist = torch.where(nbr_step[..., None], nbr_hist, 0.0)
        h = nbr_step.shape[-1]
        last = torch.where(nbr_step, torch.arange(h, device=hist.device), 0).amax(-1)
        nbr_last = torch.gather(nbr_hist, 2, last[..., None, None].expand(*last.shape, 1, 2))
        dist = torch.where(nbr_valid, torch.linalg.vector_norm(nbr_last[:, :, 0], dim=-1), math.inf)
        slot = torch.sort(dist, dim=-1, stable=True).indices
        slot = slot[:, : min(m.max_neighbours, dist.shape[1])]

        def take(a):
            idx = slot.reshape(slot.shape + (1,) * (a.dim() - 2)).expand(-1, -1, *a.shape[2:])
            return torch.gather(a, 1, idx)

        nbr_valid, nbr_step, nbr_hist = take(nbr_valid), take(nbr_step), take(nbr_hist)
        agents = torch.cat([hist[:, None], nbr_hist], dim=1) / s
        agent_mask = torch.cat([hist_mask[:, None], nbr_step], dim=1)
        nbr_cv = constant_velocity(nbr_hist, nbr_step, f, m.cv_lookback_frames)
        target_cv = constant_velocity(hist, hist_mask, f, m.cv_lookback_frames)

        b, a, t = agent_mask.shape
        feat = F.leaky_relu(self.embed(agents), m.leaky_slope)
        enc = self.enc_lstm(feat.reshape(b * a, t, -1), agent_mask.reshape(b * a, t))
        enc = enc.reshape(b, a, t, -1)
        h0, hn = enc[:, 0], enc[:, 1:]
        kv = hn.transpose(1, 2).reshape(b * t, a - 1, -1)
        q = h0.reshape(b * t, 1, -1)
        mask = nbr_step.transpose(1, 2).reshape(b * t, 1, a - 1)
        sp = self.spatial(q, kv, mask).reshape(b, t, -1)
        u = self.st_fusion(sp, sp)[:, -1]

        m_sel = min(self.cfg.diffusion.max_neighbours, a - 1)
        valid_agents = torch.cat([torch.ones_like(nbr_valid[:, :1]), nbr_valid], dim=1)
        ctx = self.context(agents, agent_mask, valid_agents)[:, 1 : 1 + m_sel]
        return u, ctx, slot, nbr_valid, nbr_cv, target_cv

    def reverse_step(self, x, temb, context, a, b, c=None, z=None):
        """One reverse step ``a x + b ε_θ(x, δ, c) (+ c z)`` on ``x [R, 2F]``."""
        eps = self.denoiser(x, temb, context)
        out = a * x + b * eps
        if z is not None:
            out = out + c * z
        return out

    def sample_units(self, ctx_sel, num_units: int, coeffs, noise=None):
        """K units per neighbour: ``ctx_sel [B, M, c]`` → ``[B, M, K, F, 2]`` (diffusion units).

        ``noise`` (optional): ``{"x_T": [B, M, K, F, 2], "z": [S, B, M, K, F, 2]}``.
        """
        b, m_sel, c = ctx_sel.shape
        f = self.cfg.data.fut_len
        rows = b * m_sel * num_units
        context = ctx_sel[:, :, None].expand(b, m_sel, num_units, c).reshape(rows, c)
        x = torch.randn(rows, 2 * f) if noise is None else noise["x_T"].reshape(rows, 2 * f)
        # 0-d tensors, not floats: torch.compile would specialise on each step's values.
        scalars = torch.tensor([[a, bc, cz] for _, a, bc, cz in coeffs], dtype=torch.float32)
        for i, (t, _, _, cz) in enumerate(coeffs):
            a, bc, c = scalars[i]
            if cz > 0.0:
                z = torch.randn(rows, 2 * f) if noise is None else noise["z"][i].reshape(rows, -1)
                x = self._step(x, self.temb[t], context, a, bc, c, z)
            else:
                x = self._step(x, self.temb[t], context, a, bc)
        return x.reshape(b, m_sel, num_units, f, 2)

    def eps_loss(self, ctx_sel, sel_valid, nbr_fut, nbr_fut_mask, cv_sel, sample_mask, t, eps):
        """The ε-loss on the M nearest neighbours' true futures (masked mean)."""
        b, m_sel = sel_valid.shape
        f = self.cfg.data.fut_len
        fm = nbr_fut_mask[:, :m_sel] & sel_valid[..., None] & sample_mask[:, None, None]
        x0 = torch.where(
            fm[..., None], (nbr_fut[:, :m_sel] - cv_sel) / self.cfg.diffusion.scale_m, 0.0
        )
        x0 = x0.reshape(b * m_sel, 2 * f)
        eps = eps.reshape(b * m_sel, 2 * f)
        xt = self.sqrt_ab[t][:, None] * x0 + self.sqrt_1mab[t][:, None] * eps
        err = torch.square(eps - self.denoiser(xt, self.temb[t], ctx_sel.reshape(b * m_sel, -1)))
        mf = fm.reshape(b * m_sel, f, 1).expand(-1, -1, 2).reshape(b * m_sel, 2 * f).to(err.dtype)
        return (err * mf).sum() / mf.sum().clamp(min=1.0)

    def head(self, u, units, sel_valid, cv_sel, target_cv):
        """Ω, the spread, the confidence fusion and the maneuver decoder.

        Returns ``(mode_lp [B, 6], lat_lp, lon_lp, mu [B, 6, F, 2], sigma, rho [B, 6, F],
        pred [B, M, F, 2] metres, spread [B, M, F, 2] metres)``.
        """
        m, dc = self.cfg.model, self.cfg.diffusion
        b, m_sel, k, f, _ = units.shape
        flat = units.reshape(b, m_sel, k, 2 * f)
        pred_scaled = self.omega(flat).reshape(b, m_sel, f, 2)
        if k < 2:
            spread_scaled = torch.zeros_like(pred_scaled)
        else:
            c4 = math.sqrt(2.0 / (k - 1)) * math.exp(math.lgamma(k / 2) - math.lgamma((k - 1) / 2))
            spread_scaled = torch.std(units, dim=2, unbiased=True) / c4
        keep = sel_valid[..., None, None]
        pred_scaled = torch.where(keep, pred_scaled, 0.0)
        spread_scaled = torch.where(keep, spread_scaled, 0.0)
        pred = torch.where(keep, cv_sel + dc.scale_m * pred_scaled, 0.0)
        feat = torch.cat(
            [
                (pred / m.position_scale_m).reshape(b, m_sel, -1),
                torch.log(spread_scaled + 0.01).reshape(b, m_sel, -1),
            ],
            dim=-1,
        )
        e = self.conf_out(F.leaky_relu(self.conf_in(feat), m.leaky_slope))
        g = self.conf_fusion(u[:, None], e, sel_valid[:, None, :])[:, 0]

        lat_lp = F.log_softmax(self.lat(g), dim=-1)
        lon_lp = F.log_softmax(self.lon(g), dim=-1)
        cond = torch.cat([g[:, None].expand(-1, 6, -1), self.onehots.expand(b, -1, -1)], dim=-1)
        cond = cond.reshape(b * 6, 1, -1).expand(-1, f, -1)  # fed at every step (CS-LSTM)
        hdec, _ = self.dec_lstm(cond)
        raw = self.dec_out(hdec).reshape(b, 6, f, 5)
        s = m.position_scale_m
        z = raw[..., :2]
        if m.residual_increments:  # μ_t = cv_t + (s / F) Σ_{τ ≤ t} z_τ (decoder.gaussian_params)
            z = torch.cumsum(z, dim=-2) / f
        mu = target_cv[:, None] + s * z
        sigma = s * torch.exp(raw[..., 2:4])
        rho = torch.tanh(raw[..., 4])
        mode_lp = (lat_lp[:, :, None] + lon_lp[:, None, :]).reshape(b, 6)
        return mode_lp, lat_lp, lon_lp, mu, sigma, rho, pred, dc.scale_m * spread_scaled

    # -- the forward pass ---------------------------------------------------------------------

    def forward(
        self, batch: dict, *, train: bool, num_units=None, method=None, steps=None, noise=None
    ) -> dict:
        """The network on a batch of torch tensors (``model_inputs`` keys, and in training the
        neighbours' futures and ``sample_mask``); ``noise`` from :func:`jax_noise` replaces
        the random draws. Returns a dict of ``Outputs`` fields (and ``"eps_loss"``)."""
        dc = self.cfg.diffusion
        k = (dc.train_units if train else dc.num_units) if num_units is None else num_units
        coeffs = step_coeffs(
            self.cfg,
            dc.sampler if method is None else method,
            dc.sampler_steps if steps is None else steps,
            dc.eta,
        )
        u, ctx, slot, nbr_valid, nbr_cv, target_cv = self._prepare(
            batch["hist"],
            batch["hist_mask"],
            batch["nbr_hist"],
            batch["nbr_hist_mask"],
            batch["nbr_id"],
        )
        b, m_sel = ctx.shape[:2]
        sel_valid, cv_sel = nbr_valid[:, :m_sel], nbr_cv[:, :m_sel]
        out = {}
        if train:
            sel = slot
            idx = sel[..., None].expand(-1, -1, batch["nbr_fut_mask"].shape[-1])
            fm = torch.gather(batch["nbr_fut_mask"], 1, idx) & nbr_valid[..., None]
            nf = torch.gather(batch["nbr_fut"], 1, idx[..., None].expand(-1, -1, -1, 2))
            nf = torch.where(fm[..., None], nf, 0.0)
            if noise is None:
                t = torch.randint(0, dc.num_steps, (b * m_sel,))
                eps = torch.randn(b * m_sel, self.cfg.data.fut_len, 2)
            else:
                t, eps = noise["eps_t"], noise["eps_noise"]
            out["eps_loss"] = self._eps_loss(
                ctx, sel_valid, nf, fm, cv_sel, batch["sample_mask"], t, eps
            )
        with torch.no_grad():  # the units: denoiser and context under stop_gradient
            units = self.sample_units(ctx.detach(), k, coeffs, noise)
        mode_lp, lat_lp, lon_lp, mu, sigma, rho, pred, spread = self._head(
            u, units, sel_valid, cv_sel, target_cv
        )
        n = batch["nbr_id"].shape[1]
        sel = slot[:, :m_sel]

        def scatter(v):
            full = torch.zeros((b, n) + v.shape[2:], dtype=v.dtype)
            return full.scatter(1, sel.reshape(sel.shape + (1,) * (v.dim() - 2)).expand_as(v), v)

        out.update(
            mode_log_probs=mode_lp,
            lat_log_probs=lat_lp,
            lon_log_probs=lon_lp,
            mu=mu,
            sigma=sigma,
            rho=rho,
            nbr_pred=scatter(pred),
            nbr_pred_mask=scatter(sel_valid),
            nbr_spread=scatter(spread),
        )
        return out

    def compile_parts(self, **kw) -> TorchCDSTraj:
        """``torch.compile`` the encoders, the reverse step, the ε-loss and the heads."""
        kw = {"dynamic": False, **kw}
        self._prepare = torch.compile(self.prepare, **kw)
        self._step = torch.compile(self.reverse_step, **kw)
        self._eps_loss = torch.compile(self.eps_loss, **kw)
        self._head = torch.compile(self.head, **kw)
        return self
