"""The peer's schedule maths (``cdstraj_jax.diffusion`` in float64 NumPy) and its building
blocks: the masked encoder LSTM, STDAN's gated attention, the context encoder, MID's
concat-squash noise estimator, Ω and the constant-velocity base.
"""

from __future__ import annotations

import math

import numpy as np

from torch_peer._torch import F, nn, torch

NEG_INF = -1e30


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
