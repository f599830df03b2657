"""The peer's NLL-stage loss and training step, and NumPy batches as torch tensors."""

from __future__ import annotations

import math

import numpy as np

from torch_peer._torch import nn, torch
from torch_peer.network import NUM_LON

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
