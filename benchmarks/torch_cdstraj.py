"""Optional PyTorch peer of the whole CDSTraj network, for ``benchmarks/model_speed.py``.

The network of ``cdstraj_jax.models`` (the same modules, sizes, neighbour compaction, K units
and sampler), written the way the PyTorch models of the STDAN lineage with a diffusion head
(CS-LSTM, STDAN, MID, LED) write it:

* the shared encoder and the decoder are ``nn.LSTM`` (one call over the whole sequence; the
  decoder is fed its condition vector at every step, as CS-LSTM does);
* the context encoder is ``nn.TransformerEncoderLayer`` (pre-norm, tanh-GELU), whose
  ``nn.MultiheadAttention`` is exactly the JAX ``SelfAttention``; the three gated attention
  blocks of STDAN (4 heads of 48 = 192 wide over a 64-wide feature, no output projection)
  are ``nn.Linear`` projections and ``F.scaled_dot_product_attention``, since
  ``nn.MultiheadAttention`` cannot hold them without parameters the network does not have;
* the noise estimator is MID's concat-squash MLP, each layer's gate and bias computed from
  ``concat[e(δ), c]`` at every step (``_hyper_gate``, ``_hyper_bias``);
* the reverse diffusion is a Python ``for`` over the steps under ``torch.inference_mode()``,
  the K units batched into the batch axis (the context repeated K times, as LED does).

It runs eager or with ``torch.compile`` (:meth:`TorchCDSTraj.compile_parts`: the encoders, one
reverse step, the ε-loss and the heads are compiled; the Python loop over the steps calls the
compiled step, as diffusion code compiles its network).

Same network: :func:`load_jax_params` copies the JAX parameters in (``nn.LSTM``'s second bias
``b_hh``, redundant with ``b_ih``, is a zero buffer, not a parameter, so the parameter counts
are equal), and with the JAX model's own noise (:func:`jax_noise`) the outputs agree to float
tolerance (:func:`compare`; ``python benchmarks/torch_cdstraj.py --check``;
``tests/test_torch_peer.py``). The JAX parameters carry only their architecture, so the
functions that need the run's config (sizes, the schedule, the sampler) take it beside them.

Install the CPU build with ``pip install torch==2.13.0``. Without torch it prints why and exits
with status 0 (``--json``: a JSON line with ``"skipped"``).

Usage::

    python benchmarks/torch_cdstraj.py --check [--config configs/ngsim.py] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

try:
    import torch
    import torch.nn.functional as F
    from torch import nn
except ImportError:  # an optional benchmark dependency: main() says so and exits 0
    torch = F = None

    class nn:  # noqa: N801 - lets the class definitions below load without torch
        Module = object


sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

NEG_INF = -1e30
NUM_LAT, NUM_LON = 3, 2
IMPLS = ("torch-eager", "torch-compile")


# --------------------------------------------------------------------------------------------
# Schedule and sampler coefficients (the maths of cdstraj_jax.diffusion, in float64 NumPy).
# --------------------------------------------------------------------------------------------


def check_supported(cfg) -> None:
    """The peer implements the full model with the configs' diffusion settings only."""
    m, dc = cfg.model, cfg.diffusion
    switches = ("use_diffusion", "use_temporal_encoder", "use_spatial_encoder", "use_st_fusion")
    off = [s for s in (*switches, "use_maneuver_decoder") if not getattr(m, s)]
    if off or not m.residual_to_cv:
        raise SystemExit(f"torch peer: only the full model is implemented ({off} off)")
    if dc.schedule != "linear" or (dc.prediction or "eps") != "eps" or dc.clip_x0 is not None:
        raise SystemExit("torch peer: only the linear schedule, ε-prediction and no clip")
    if (dc.timestep_spacing or "trailing") != "trailing":
        raise SystemExit("torch peer: only trailing timestep spacing")


def schedule_arrays(cfg) -> dict[str, np.ndarray]:
    """``√ᾱ_t``, ``√(1 − ᾱ_t)`` (float32, from float64 as ``schedule_from_betas``) and the
    float64 ``ᾱ_t`` for the sampler coefficients."""
    dc = cfg.diffusion
    betas = np.linspace(dc.beta_start, dc.beta_end, dc.num_steps, dtype=np.float64)
    ab = np.cumprod(1.0 - betas)
    return {
        "betas": betas,
        "alpha_bars": ab,
        "sqrt_ab": np.sqrt(ab).astype(np.float32),
        "sqrt_1mab": np.sqrt(1.0 - ab).astype(np.float32),
    }


def step_coeffs(cfg, method: str, num_inference_steps: int | None, eta: float = 0.0):
    """``[(t, a, b, c)]`` per reverse step, ``x_prev = a x_t + b ε̂ + c z``, trailing spacing
    (``torch_denoise.step_coeffs``: the maths of ``diffusion.DDPM`` / ``diffusion.DDIM``)."""
    from torch_denoise import step_coeffs as coeffs

    s = schedule_arrays(cfg)
    return coeffs(s["betas"], s["alpha_bars"], method, num_inference_steps, eta)


def sinusoidal(pos: np.ndarray, dim: int, max_period: float = 10_000.0) -> np.ndarray:
    """``encoders.sinusoidal_embedding``: ``[sin(p ω_j), cos(p ω_j)]`` (float32 maths)."""
    half = dim // 2
    freqs = np.exp(-math.log(max_period) * np.arange(half, dtype=np.float32) / half)
    args = np.asarray(pos, np.float32)[..., None] * freqs.astype(np.float32)
    emb = np.concatenate([np.sin(args), np.cos(args)], axis=-1).astype(np.float32)
    if dim % 2:
        emb = np.concatenate([emb, np.zeros_like(emb[..., :1])], axis=-1)
    return emb


# --------------------------------------------------------------------------------------------
# Modules.
# --------------------------------------------------------------------------------------------


def _merged_bias_lstm(in_dim: int, hidden: int) -> nn.Module:
    """``nn.LSTM`` whose redundant second bias ``b_hh`` is a zero buffer, not a parameter."""
    lstm = nn.LSTM(in_dim, hidden, batch_first=True)
    del lstm.bias_hh_l0
    lstm.register_buffer("bias_hh_l0", torch.zeros(4 * hidden))
    lstm._init_flat_weights()
    return lstm


class MaskedLSTM(nn.Module):
    """The encoder LSTM: one ``nn.LSTM`` call, with absent steps skipped.

    The JAX LSTM carries its state unchanged over a step whose mask is False. That is the
    LSTM run over the valid steps alone: they are moved to the front of each sequence (a
    stable sort), one ``nn.LSTM`` call runs the compacted sequences (its outputs there depend
    only on the valid steps), and the output at step ``t`` is the compacted output after the
    valid steps up to ``t`` (zeros before the first one).
    """

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.lstm = _merged_bias_lstm(in_dim, hidden)

    def forward(self, x, mask):
        """``x [R, T, in]``, ``mask [R, T]`` bool → ``[R, T, hidden]``."""
        order = torch.sort((~mask).to(torch.uint8), dim=1, stable=True).indices
        xc = torch.gather(x, 1, order[..., None].expand_as(x))
        out, _ = self.lstm(xc)
        pos = torch.cumsum(mask.to(torch.int64), dim=1) - 1
        y = torch.gather(out, 1, pos.clamp(min=0)[..., None].expand(-1, -1, out.shape[-1]))
        return torch.where((pos >= 0)[..., None], y, 0.0)


class GatedAttention(nn.Module):
    """STDAN's attention block: ``LayerNorm(q + κ(Υ) ⊙ σ(κ'(Υ)))``, ``Υ`` multi-head attention
    of ``W_Q q`` over ``W_K kv``, ``W_V kv``; a row with no valid key gets ``G = 0``."""

    def __init__(self, query_dim: int, kv_dim: int, heads: int, head_dim: int):
        super().__init__()
        inner = heads * head_dim
        self.heads, self.head_dim = heads, head_dim
        self.q = nn.Linear(query_dim, inner)
        self.k = nn.Linear(kv_dim, inner)
        self.v = nn.Linear(kv_dim, inner)
        self.gate_value = nn.Linear(inner, query_dim)
        self.gate_gate = nn.Linear(inner, query_dim)
        self.norm = nn.LayerNorm(query_dim, eps=1e-6)

    def forward(self, q, kv, mask=None):
        """``q [R, Tq, Dq]``, ``kv [R, Tk, Dk]``, ``mask [R, Tq, Tk]`` bool or None (all)."""
        r, tq, tk, h, d = q.shape[0], q.shape[1], kv.shape[1], self.heads, self.head_dim
        qh = self.q(q).view(r, tq, h, d).transpose(1, 2)
        kh = self.k(kv).view(r, tk, h, d).transpose(1, 2)
        vh = self.v(kv).view(r, tk, h, d).transpose(1, 2)
        bias = None
        if mask is not None:
            bias = torch.zeros(mask.shape, dtype=q.dtype, device=q.device)
            bias = bias.masked_fill(~mask, NEG_INF)[:, None]
        ups = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=bias)
        ups = ups.transpose(1, 2).reshape(r, tq, h * d)
        g = self.gate_value(ups) * torch.sigmoid(self.gate_gate(ups))
        if mask is not None:
            g = torch.where(mask.any(-1, keepdim=True), g, 0.0)
        return self.norm(q + g)


def _gelu_tanh(x):
    return F.gelu(x, approximate="tanh")


class ContextEncoder(nn.Module):
    """The transformer context encoder: a token per agent, pre-norm transformer layers."""

    def __init__(self, hist_len: int, dim: int, layers: int, heads: int, ffn: int):
        super().__init__()
        self.token = nn.Linear(3 * hist_len, dim)
        self.target_embed = nn.Parameter(torch.zeros(dim))
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                dim,
                heads,
                ffn,
                dropout=0.0,
                activation=_gelu_tanh,
                layer_norm_eps=1e-6,
                batch_first=True,
                norm_first=True,
            )
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, hist, mask, valid):
        """``hist [B, A, T, 2]``, ``mask [B, A, T]``, ``valid [B, A]`` → ``[B, A, d]``."""
        tok = torch.cat([hist.flatten(2), mask.to(hist.dtype)], dim=-1)
        x = self.token(tok)
        x = torch.cat([x[:, :1] + self.target_embed, x[:, 1:]], dim=1)
        for layer in self.layers:
            x = layer(x, src_key_padding_mask=~valid)
        return self.norm(x)


class ConcatSquashLinear(nn.Module):
    """MID's concat-squash layer: ``W x · σ(G [e(δ); c]) + H [e(δ); c]``."""

    def __init__(self, dim_in: int, dim_out: int, dim_ctx: int):
        super().__init__()
        self._layer = nn.Linear(dim_in, dim_out)
        self._hyper_bias = nn.Linear(dim_ctx, dim_out, bias=False)
        self._hyper_gate = nn.Linear(dim_ctx, dim_out)

    def forward(self, ctx, x):
        gate = torch.sigmoid(self._hyper_gate(ctx))
        bias = self._hyper_bias(ctx)
        return self._layer(x) * gate + bias


class NoiseEstimator(nn.Module):
    """``ε_θ``: concat-squash MLP over the flattened future, SiLU between layers."""

    def __init__(self, fut_len: int, context_dim: int, hidden, time_dim: int):
        super().__init__()
        dims = (2 * fut_len, *hidden, 2 * fut_len)
        self.layers = nn.ModuleList(
            ConcatSquashLinear(a, b, time_dim + context_dim)
            for a, b in zip(dims[:-1], dims[1:], strict=True)
        )

    def forward(self, x, temb, context):
        """``x [R, 2F]``, ``temb [R, e]`` or ``[e]``, ``context [R, c]`` → ``ε̂ [R, 2F]``."""
        temb = temb.expand(x.shape[0], -1) if temb.dim() == 1 else temb
        ctx = torch.cat([temb, context], dim=-1)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(ctx, x)
            if i < last:
                x = F.silu(x)
        return x


class Omega(nn.Module):
    """``Ω``: DeepSets map of the K units, ``ρ(mean_k φ(unit_k))``."""

    def __init__(self, fut_len: int, hidden: int):
        super().__init__()
        d = 2 * fut_len
        self.phi1, self.phi2 = nn.Linear(d, hidden), nn.Linear(hidden, hidden)
        self.rho1, self.rho2 = nn.Linear(hidden, hidden), nn.Linear(hidden, d)

    def forward(self, units):
        """``units [B, M, K, 2F]`` → ``[B, M, 2F]``."""
        pooled = self.phi2(F.silu(self.phi1(units))).mean(dim=2)
        return self.rho2(F.silu(self.rho1(F.silu(pooled))))


def constant_velocity(pos, mask, fut_len: int, lookback: int):
    """``models.geometry.constant_velocity``: ``pos [..., H, 2]``, ``mask [..., H]``."""
    h = pos.shape[-2]
    idx = torch.arange(h, device=pos.device)
    last = torch.where(mask, idx, -1).amax(dim=-1)
    lastc = last.clamp(min=0)

    def at(i):
        return torch.gather(pos, -2, i.clamp(min=0)[..., None, None].expand(*i.shape, 1, 2))[
            ..., 0, :
        ]

    def valid_at(i):
        return torch.gather(mask, -1, i.clamp(min=0)[..., None])[..., 0] & (i >= 0)

    ok = last >= 0
    k = torch.zeros_like(last)
    for j in range(1, lookback + 1):
        ok = ok & valid_at(last - j)
        k = k + ok.to(last.dtype)
    p_last = at(lastc)
    v = torch.where(
        (k > 0)[..., None], (p_last - at(lastc - k)) / k.clamp(min=1)[..., None].to(pos.dtype), 0.0
    )
    ahead = (h - 1 - lastc)[..., None] + torch.arange(1, fut_len + 1, device=pos.device)
    return p_last[..., None, :] + ahead[..., None].to(pos.dtype) * v[..., None, :]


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
        mu = target_cv[:, None] + s * raw[..., :2]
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


# --------------------------------------------------------------------------------------------
# The NLL-stage loss (cdstraj_jax.training.losses and loop.make_loss_fn).
# --------------------------------------------------------------------------------------------


LOG_2PI = math.log(2.0 * math.pi)


def _bivariate_nll(mu, sigma, rho, y):
    sx, sy = sigma[..., 0].clamp(min=1e-6), sigma[..., 1].clamp(min=1e-6)
    zx, zy = (y[..., 0] - mu[..., 0]) / sx, (y[..., 1] - mu[..., 1]) / sy
    omr = (1.0 - rho**2).clamp(min=1e-6)
    quad = (zx**2 + zy**2 - 2.0 * rho * zx * zy) / (2.0 * omr)
    return LOG_2PI + torch.log(sx) + torch.log(sy) + 0.5 * torch.log(omr) + quad


def _masked_mean(x, mask):
    m = mask.to(x.dtype).expand_as(x)
    return torch.where(m > 0, x, 0.0).sum() / m.sum().clamp(min=1.0)


def nll_stage_loss(cfg, out: dict, batch: dict):
    """``traj_w · NLL(true mode) + maneuver_w · CE + eps_w · ε-loss + nbr_w · MSE(Ω)``."""
    tc = cfg.train
    fut, fut_mask, sm = batch["fut"], batch["fut_mask"], batch["sample_mask"]
    lat, lon = batch["lat_maneuver"].long(), batch["lon_maneuver"].long()
    mode = lat * NUM_LON + lon
    mask = fut_mask & sm[:, None]
    fut = torch.where(mask[..., None], fut, 0.0)
    bi = torch.arange(fut.shape[0])
    nll = _bivariate_nll(out["mu"][bi, mode], out["sigma"][bi, mode], out["rho"][bi, mode], fut)
    ce = -out["lat_log_probs"].gather(1, lat[:, None])[:, 0]
    ce = ce - out["lon_log_probs"].gather(1, lon[:, None])[:, 0]
    nmask = batch["nbr_fut_mask"] & out["nbr_pred_mask"][..., None] & sm[:, None, None]
    nf = torch.where(nmask[..., None], batch["nbr_fut"], 0.0)
    nbr = _masked_mean(torch.square(out["nbr_pred"] - nf).sum(-1), nmask)
    return (
        tc.traj_weight * _masked_mean(nll, mask)
        + tc.maneuver_weight * _masked_mean(ce, sm)
        + tc.eps_weight * out["eps_loss"]
        + tc.nbr_weight * nbr
    )


def make_optimizer(cfg, model):
    """AdamW at the config's rate and decay (the JAX step clips the global norm too)."""
    return torch.optim.AdamW(
        model.parameters(), lr=cfg.train.learning_rate, weight_decay=cfg.train.weight_decay
    )


def train_step(cfg, model, opt, batch) -> float:
    """One NLL-stage step: forward, loss, backward, clip to the global norm, AdamW."""
    opt.zero_grad(set_to_none=True)
    out = model(batch, train=True)
    loss = nll_stage_loss(cfg, out, batch)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip_norm)
    opt.step()
    return loss.detach()


# --------------------------------------------------------------------------------------------
# Batches, parameters and noise shared with the JAX model.
# --------------------------------------------------------------------------------------------

BATCH_KEYS = {
    "hist": torch.float32 if torch else None,
    "hist_mask": torch.bool if torch else None,
    "nbr_hist": torch.float32 if torch else None,
    "nbr_hist_mask": torch.bool if torch else None,
    "nbr_id": torch.int64 if torch else None,
    "nbr_fut": torch.float32 if torch else None,
    "nbr_fut_mask": torch.bool if torch else None,
    "sample_mask": torch.bool if torch else None,
    "fut": torch.float32 if torch else None,
    "fut_mask": torch.bool if torch else None,
    "lat_maneuver": torch.int64 if torch else None,
    "lon_maneuver": torch.int64 if torch else None,
}


def to_torch_batch(batch: dict) -> dict:
    """The arrays of a NumPy batch the network and its loss read, as torch tensors."""
    out = {
        k: torch.as_tensor(np.asarray(batch[k])).to(dt)
        for k, dt in BATCH_KEYS.items()
        if k in batch
    }
    if "sample_mask" not in out:
        out["sample_mask"] = torch.ones(out["hist"].shape[0], dtype=torch.bool)
    return out


def param_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def jax_flat_params(params) -> dict[str, np.ndarray]:
    """A JAX ``Params`` as ``{"a.b.0.kernel": array}`` (NumPy)."""
    import jax

    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params.state)[0]:
        names = []
        for p in path:
            name = getattr(p, "key", getattr(p, "idx", getattr(p, "name", None)))
            names.append(str(name))
        if names and names[-1] == "value":
            names = names[:-1]
        flat[".".join(names)] = np.asarray(leaf)
    return flat


def load_jax_params(model: TorchCDSTraj, flat: dict[str, np.ndarray]) -> None:
    """Copy the JAX parameters (:func:`jax_flat_params`) into ``model``; every parameter of
    ``model`` and every JAX array is used exactly once."""
    used = set()

    def get(name):
        used.add(name)
        return torch.from_numpy(np.array(flat[name], copy=True))

    def linear(mod, prefix, bias=True):
        mod.weight.data.copy_(get(f"{prefix}.kernel").T)
        if bias:
            mod.bias.data.copy_(get(f"{prefix}.bias"))

    def lstm(mod, prefix):
        mod.weight_ih_l0.data.copy_(get(f"{prefix}.input.kernel").T)
        mod.bias_ih_l0.data.copy_(get(f"{prefix}.input.bias"))
        mod.weight_hh_l0.data.copy_(get(f"{prefix}.recurrent.kernel").T)

    def norm(mod, prefix):
        mod.weight.data.copy_(get(f"{prefix}.scale"))
        mod.bias.data.copy_(get(f"{prefix}.bias"))

    def gated(mod, prefix):
        for n in ("q", "k", "v"):
            linear(getattr(mod, n), f"{prefix}.{n}")
        linear(mod.gate_value, f"{prefix}.gate.value")
        linear(mod.gate_gate, f"{prefix}.gate.gate")
        norm(mod.norm, f"{prefix}.norm")

    with torch.no_grad():
        linear(model.embed, "temporal.embed")
        lstm(model.enc_lstm.lstm, "temporal.lstm")
        gated(model.spatial, "spatial.attn")
        gated(model.st_fusion, "st_fusion.attn")
        ctx = model.context
        linear(ctx.token, "context.token")
        ctx.target_embed.data.copy_(get("context.target_embed"))
        for i, layer in enumerate(ctx.layers):
            p = f"context.layers.{i}"
            w = [get(f"{p}.attn.{n}.kernel").T for n in "qkv"]
            layer.self_attn.in_proj_weight.data.copy_(torch.cat(w, dim=0))
            layer.self_attn.in_proj_bias.data.copy_(
                torch.cat([get(f"{p}.attn.{n}.bias") for n in "qkv"])
            )
            linear(layer.self_attn.out_proj, f"{p}.attn.o")
            linear(layer.linear1, f"{p}.ffn1")
            linear(layer.linear2, f"{p}.ffn2")
            norm(layer.norm1, f"{p}.norm1")
            norm(layer.norm2, f"{p}.norm2")
        norm(ctx.norm, "context.norm")
        for i, layer in enumerate(model.denoiser.layers):
            p = f"denoiser.layers.{i}"
            linear(layer._layer, f"{p}.main")
            gate = torch.cat([get(f"{p}.gate_time.kernel"), get(f"{p}.gate_ctx.kernel")], dim=0)
            layer._hyper_gate.weight.data.copy_(gate.T)
            layer._hyper_gate.bias.data.copy_(get(f"{p}.gate_ctx.bias"))
            bias = torch.cat([get(f"{p}.bias_time.kernel"), get(f"{p}.bias_ctx.kernel")], dim=0)
            layer._hyper_bias.weight.data.copy_(bias.T)
        for n in ("phi1", "phi2", "rho1", "rho2"):
            linear(getattr(model.omega, n), f"omega.{n}")
        linear(model.conf_in, "conf_in")
        linear(model.conf_out, "conf_out")
        gated(model.conf_fusion, "conf_fusion")
        linear(model.lat, "decoder.heads.lat")
        linear(model.lon, "decoder.heads.lon")
        lstm(model.dec_lstm, "decoder.traj.lstm")
        linear(model.dec_out, "decoder.traj.out")
    unused = set(flat) - used
    if unused:
        raise ValueError(f"JAX parameters not copied: {sorted(unused)}")


def jax_noise(
    cfg,
    batch: dict,
    key,
    *,
    train: bool,
    num_units: int,
    sampler,
) -> dict:
    """The noise the JAX model of ``cfg`` draws for ``(batch, key)`` under ``sampler`` (a
    ``diffusion`` sampler value), as torch tensors.

    The derivation of ``CDSTraj.diffuse`` and ``diffusion.sample``: ``key → (key_eps,
    key_units)``; one key per sample, folded with each diffused neighbour's id; each split into
    ``(key_init, key_steps)``, ``x_T = N(key_init, [K, F, 2])`` and one key per reverse step for
    its ``z``; in training ``key_eps → (key_t, key_ε)`` gives the ε-loss's steps and noise.
    """
    import jax
    import jax.numpy as jnp

    from cdstraj_jax.models import cdstraj
    from cdstraj_jax.models.network import Architecture, _inputs

    arch = Architecture.of(cfg)
    dc, f = cfg.diffusion, cfg.data.fut_len
    timesteps, _ = sampler.timesteps(dc.num_steps)

    @jax.jit
    def all_draws(batch, key):
        x = _inputs(batch, arch, train=False)
        m_sel = min(dc.max_neighbours, x["nbr_valid"].shape[1])
        ids = x["nbr_id"][:, :m_sel]
        b = ids.shape[0]
        key_eps, key_units = jax.random.split(key)
        sample_keys = jax.random.split(key_units, b)
        keys = jax.vmap(lambda k, i: jax.vmap(lambda j: jax.random.fold_in(k, j))(i))(
            sample_keys, ids.astype(jnp.uint32)
        )

        def draws(k):
            k_init, k_steps = jax.random.split(k)
            x_t = jax.random.normal(k_init, (num_units, f, 2))
            z = jax.vmap(lambda s: jax.random.normal(s, (num_units, f, 2)))(
                jax.random.split(k_steps, len(timesteps))
            )
            return x_t, z

        x_t, z = jax.vmap(jax.vmap(draws))(keys)  # [B, M, K, F, 2], [B, M, S, K, F, 2]
        key_t, key_e = jax.random.split(key_eps)
        t = jax.random.randint(key_t, (b * m_sel,), 0, dc.num_steps, dtype=jnp.int32)
        e = jax.random.normal(key_e, (b * m_sel, f, 2))
        return x_t, z, t, e

    x_t, z, t, e = all_draws(cdstraj.model_inputs(batch, train=False), key)
    out = {
        "x_T": torch.from_numpy(np.asarray(x_t)),
        "z": torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.asarray(z), 2, 0))),
    }
    if not sampler.stochastic:
        out["z"] = None
    if train:
        out["eps_t"] = torch.from_numpy(np.asarray(t).astype(np.int64))
        out["eps_noise"] = torch.from_numpy(np.asarray(e))
    return out


def compare(
    cfg,
    params,
    batch: dict,
    key,
    *,
    method=None,
    steps=None,
    num_units=None,
    grads: bool = True,
    jitter: float = 0.01,
) -> dict:
    """Run the JAX model of ``(cfg, params)`` and its peer (the JAX weights copied in, the JAX
    noise) on ``batch``.

    Inference samples with ``method`` (``None``: ``diffusion.sampler``) over ``steps`` steps
    (``None``: ``diffusion.sampler_steps``), the config's η and spacing, and ``num_units``
    units (``None``: ``diffusion.num_units``); training with the config's own sampling.

    Returns the parameter counts and, per output (inference: the six modes' probabilities and
    Gaussians, the neighbours' predictions and spreads; training: the NLL-stage loss and, with
    ``grads``, every parameter's gradient), the largest absolute difference and the largest
    value it is measured against. ``jitter``: every parameter gets ``jitter · N(0, 1)`` added
    first (see below).
    """
    import jax
    import jax.numpy as jnp
    from train_step import config_sampler

    from cdstraj_jax.models import cdstraj
    from cdstraj_jax.training import loop

    dc = cfg.diffusion
    if jitter:
        # The initial biases are 0, and the target sits at its own frame's origin at t0, so
        # the embedding's LeakyReLU sees exactly 0 there: JAX's derivative at 0 is 1, torch's
        # is the slope. Jittered parameters (as trained ones are) have no such ties.
        @jax.jit
        def jittered(p):
            leaves, tree = jax.tree.flatten(p)
            keys = jax.random.split(jax.random.key(12345), len(leaves))
            noisy = [
                x + jitter * jax.random.normal(k, x.shape, x.dtype)
                for x, k in zip(leaves, keys, strict=True)
            ]
            return jax.tree.unflatten(tree, noisy)

        params = jittered(params)
    method = dc.sampler if method is None else method
    steps = dc.sampler_steps if steps is None else steps
    k = dc.num_units if num_units is None else num_units
    model = TorchCDSTraj(cfg)
    load_jax_params(model, jax_flat_params(params))
    tb = to_torch_batch(batch)
    res = {"params_jax": cdstraj.param_count(params), "params_torch": param_count(model)}

    def diff(name, a, b):
        a, b = np.asarray(a, np.float64), b.detach().numpy().astype(np.float64)
        res[name] = {"max_abs": float(np.max(np.abs(a - b))), "max_ref": float(np.max(np.abs(a)))}

    schedule = cdstraj.default_schedule(cfg)
    sampler = config_sampler(cfg, method, steps)
    jo = cdstraj.predict(params, batch, key, schedule=schedule, sampler=sampler, num_units=k)
    noise = jax_noise(cfg, batch, key, train=False, num_units=k, sampler=sampler)
    with torch.inference_mode():
        to = model(tb, train=False, num_units=k, method=method, steps=steps, noise=noise)
    for name in ("mode_log_probs", "mu", "sigma", "rho", "nbr_pred", "nbr_spread"):
        diff(name, getattr(jo, name), to[name])
    res["nbr_pred_mask_equal"] = bool(
        np.array_equal(np.asarray(jo.nbr_pred_mask), to["nbr_pred_mask"].numpy())
    )

    # The NLL-stage loss and its gradient (training path: train_units, the config's sampler).
    loss_fn = loop.make_loss_fn(cfg, "nll")
    jb = cdstraj.model_inputs(batch, train=True)
    jb.update({kk: jnp.asarray(batch[kk]) for kk in cdstraj.LOSS_KEYS})
    jb.setdefault("sample_mask", jnp.ones(len(batch["hist"]), bool))

    training = cdstraj.default_sampling(cfg, train=True)

    def objective(p):
        return loss_fn(cdstraj.apply(p, jb, key=key, train=True, **training), jb)[0]

    jloss, jgrad = jax.jit(jax.value_and_grad(objective))(params)
    tnoise = jax_noise(
        cfg,
        batch,
        key,
        train=True,
        num_units=training["num_units"],
        sampler=training["sampler"],
    )
    tout = model(tb, train=True, noise=tnoise)
    tloss = nll_stage_loss(cfg, tout, tb)
    diff("loss", jloss, tloss)
    if grads:
        tloss.backward()
        shadow = TorchCDSTraj(cfg)
        load_jax_params(shadow, jax_flat_params(jgrad))
        worst = {"max_abs": 0.0, "max_ref": 0.0, "worst_param": None}
        for (name, p), (_, g) in zip(
            model.named_parameters(), shadow.named_parameters(), strict=True
        ):
            d = float((p.grad - g).abs().max()) if p.grad is not None else float(g.abs().max())
            worst["max_ref"] = max(worst["max_ref"], float(g.abs().max()))
            if d > worst["max_abs"]:
                worst.update(max_abs=d, worst_param=name)
        res["grads"] = worst
    return res


# --------------------------------------------------------------------------------------------
# Timing (the --serve protocol of model_speed.py).
# --------------------------------------------------------------------------------------------


def _lstm_flops(*args, out_shape=None, **kw):
    """``aten.mkldnn_rnn_layer``: ``input [T, N, in]``, ``w_ih [4h, in]``, ``w_hh [4h, h]``."""
    inp, w_ih, w_hh = args[0], args[1], args[2]
    t, n = inp[0], inp[1]
    return 2 * t * n * w_ih[0] * (w_ih[1] + w_hh[1])


def _lstm_backward_flops(*args, out_shape=None, **kw):
    """Backward of the LSTM layer: the gradients of the input, the state and both weights,
    twice the forward's matmul work."""
    inp, w_ih, w_hh = args[0], args[1], args[2]
    t, n = inp[0], inp[1]
    return 4 * t * n * w_ih[0] * (w_ih[1] + w_hh[1])


def count_flops(fn) -> int:
    """Matmul FLOPs (2·MACs) of ``fn()`` by ``torch.utils.flop_counter`` (``nn.LSTM``'s
    oneDNN kernel counted by its shapes)."""
    from torch.utils.flop_counter import FlopCounterMode

    aten = torch.ops.aten
    custom = {aten.mkldnn_rnn_layer: _lstm_flops}
    if hasattr(aten, "mkldnn_rnn_layer_backward"):
        custom[aten.mkldnn_rnn_layer_backward] = _lstm_backward_flops
    with FlopCounterMode(display=False, custom_mapping=custom) as fc:
        fn()
    return int(fc.get_total_flops())


def make_peak(n: int = 2048):
    """``once() -> seconds`` of an ``n×n @ n×n`` fp32 matmul, and its FLOPs."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b

    def once() -> float:
        t0 = time.perf_counter()
        a @ b
        return time.perf_counter() - t0

    return once, 2 * n**3


def parse_case(case: str) -> dict:
    """``train-b64`` → ``{"kind": "train", "batch": 64}``; ``predict-b32-ddim10`` → also
    ``method``, ``steps``."""
    parts = case.split("-")
    out = {"kind": parts[0], "batch": int(parts[1][1:])}
    if out["kind"] == "predict":
        spec = parts[2]
        method = spec.rstrip("0123456789")
        out.update(method=method, steps=int(spec[len(method) :]))
    return out


class Runner:
    """One implementation (eager or compiled) of one case, ready to time."""

    def __init__(
        self,
        cfg,
        flat_params,
        impl: str,
        case: str,
        batch_np: dict,
        num_units: int,
        warmup_calls: int = 2,
    ):
        self.cfg, self.impl, self.case = cfg, impl, parse_case(case)
        torch.manual_seed(0)
        self.model = TorchCDSTraj(cfg)
        load_jax_params(self.model, flat_params)
        if impl == "torch-compile":
            self.model.compile_parts()
        self.batch = to_torch_batch(batch_np)
        self.num_units = num_units
        if self.case["kind"] == "train":
            self.model.train()
            self.opt = make_optimizer(cfg, self.model)
        else:
            self.model.eval()
        t0 = time.perf_counter()
        if impl == "torch-eager":  # one warm-up call, its FLOPs counted
            self.gflop = count_flops(self.call) / 1e9
        else:  # the first call compiles, the second warms up; compiled code runs no aten ops
            for _ in range(warmup_calls):  # to count, so the same network's eager count stands
                self.call()
            self.gflop = None
        self.compile_seconds = time.perf_counter() - t0

    def call(self):
        if self.case["kind"] == "train":
            return train_step(self.cfg, self.model, self.opt, self.batch)
        with torch.inference_mode():
            out = self.model(
                self.batch,
                train=False,
                num_units=self.num_units,
                method=self.case["method"],
                steps=self.case["steps"],
            )
        return out["mu"]

    def once(self) -> float:
        t0 = time.perf_counter()
        self.call()
        return time.perf_counter() - t0


def serve(args) -> None:
    """JSON lines on stdin: ``{"cmd": "prepare", "impl", "case"}`` → ``{"compile_seconds",
    "gflop"}``; ``{"cmd": "run", "impl", "case"}`` → ``{"seconds"}``; ``{"cmd": "peak"}`` →
    ``{"gflop_per_s"}``; ``{"cmd": "drop", "case"}`` frees a case's runners."""
    from cdstraj_jax.config import Config, load_config, override

    cfg = load_config(args.config, args.set) if args.config else override(Config(), args.set)
    data = np.load(args.data, allow_pickle=False)
    flat = {k[len("param/") :]: data[k] for k in data.files if k.startswith("param/")}
    runners: dict[tuple[str, str], Runner] = {}
    peak_once, peak_flop = make_peak()
    print(
        json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads()}),
        flush=True,
    )
    for line in sys.stdin:
        req = json.loads(line)
        cmd = req["cmd"]
        if cmd == "prepare":
            case = req["case"]
            prefix = f"batch/{case}/"
            batch = {k[len(prefix) :]: data[k] for k in data.files if k.startswith(prefix)}
            r = Runner(
                cfg,
                flat,
                req["impl"],
                case,
                batch,
                req.get("num_units") or cfg.diffusion.num_units,
                req.get("warmup_calls", 2),
            )
            runners[(req["impl"], case)] = r
            reply = {"compile_seconds": r.compile_seconds, "gflop": r.gflop}
        elif cmd == "run":
            reply = {"seconds": runners[(req["impl"], req["case"])].once()}
        elif cmd == "peak":
            reply = {"gflop_per_s": peak_flop / peak_once() / 1e9}
        elif cmd == "drop":
            for key in [k for k in runners if k[1] == req["case"]]:
                del runners[key]
            reply = {}
        else:
            break
        print(json.dumps(reply), flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/ngsim.py")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--check", action="store_true", help="compare with the JAX model")
    p.add_argument("--batch", type=int, default=8, help="--check: batch size (8)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--serve", action="store_true", help="the timing protocol of model_speed.py")
    p.add_argument(
        "--data",
        help="--check: a sample directory (default: the bundled SUMO scenes); "
        "--serve: the .npz of parameters and batches",
    )
    return p.parse_args(argv)


def check(args) -> dict:
    """:func:`compare` on ``--batch`` training windows of ``--data`` (a sample directory; default
    the bundled SUMO scenes), under the config's sampler and exact DDPM."""
    import jax
    from train_step import benchmark_config, bundled_samples

    from cdstraj_jax.data.dataset import SampleDataset
    from cdstraj_jax.models import cdstraj

    cfg = benchmark_config(args.config, args.set, args.batch)
    params = cdstraj.init(jax.random.key(0), cfg)
    if args.data:
        batch = next(SampleDataset(args.data).batches("train", args.batch, seed=0))
    else:
        with bundled_samples(cfg) as ds:
            batch = next(ds.batches("train", args.batch, seed=0))
    out = {}
    dc = cfg.diffusion
    for method, steps in ((dc.sampler, dc.sampler_steps), ("ddpm", dc.num_steps)):
        out[f"{method}{steps}"] = compare(
            cfg,
            params,
            batch,
            jax.random.key(1),
            method=method,
            steps=steps,
            grads=method == cfg.diffusion.sampler,
        )
    return out


def main(argv=None) -> None:
    args = parse_args(argv)
    if torch is None:
        msg = "torch is not installed; skipping the PyTorch peer (pip install torch==2.13.0)"
        print(json.dumps({"skipped": msg}) if args.json or args.serve else msg, flush=True)
        return
    if args.serve:
        serve(args)
    elif args.check:
        res = check(args)
        print(json.dumps(res) if args.json else json.dumps(res, indent=1))
    else:
        raise SystemExit("nothing to do: --check or --serve (see benchmarks/model_speed.py)")


if __name__ == "__main__":
    main()
