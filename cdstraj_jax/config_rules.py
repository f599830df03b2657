"""What makes a config usable: one rule per key, checked before any work.

:func:`validate` is called by :func:`cdstraj_jax.config.override` (so by every config the CLI
builds) and by ``train()``. A rule is one line of :data:`RULES`: the dotted key, a test of the
value (and of the whole config where it depends on another key), and what the value must be.
"""

from __future__ import annotations

import math

from cdstraj_jax import diffusion
from cdstraj_jax.errors import InputError


def _finite(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def positive(v, cfg=None) -> bool:
    return _finite(v) and v > 0


def non_negative(v, cfg=None) -> bool:
    return _finite(v) and v >= 0


def at_least(n):
    return lambda v, cfg=None: isinstance(v, int) and not isinstance(v, bool) and v >= n


def optional(rule):
    return lambda v, cfg=None: v is None or rule(v, cfg)


def fraction(v, cfg=None) -> bool:
    return _finite(v) and 0 <= v <= 1


def one_of(choices: tuple[str, ...]):
    return lambda v, cfg=None: isinstance(v, str) and v in choices


LR_SCHEDULES = ("cosine", "constant")
"""The ``train.lr_schedule`` values: warmup and cosine decay, or a constant rate."""
CHECKPOINT_SELECTIONS = ("val", "last")
"""The ``train.checkpoint_selection`` values: the best validation, or the newest epoch."""
EARLY_STOPPING_AGAINST = ("best", "stage_best")
"""The ``train.early_stopping_against`` values: what a validation must beat to reset the
patience count (the best so far over all stages, or the best so far in its own stage)."""
CHECKPOINT_KINDS = ("best", "last")
"""The ``train.init_from_checkpoint`` values (the checkpoints a run keeps): the best on
validation, or the latest."""


def _choice(key: str, choices: tuple[str, ...]) -> tuple:
    return (key, one_of(choices), f"one of {', '.join(choices)}")


RULES = [
    ("data.sample_hz", positive, "> 0 Hz"),
    ("data.base_hz", positive, "> 0 Hz"),
    ("data.hist_len", at_least(2), "an integer >= 2"),
    ("data.fut_len", at_least(1), "an integer >= 1"),
    ("data.t0_stride", at_least(1), "an integer >= 1"),
    ("data.eval_t0_stride", optional(at_least(1)), "null or an integer >= 1"),
    ("data.min_fut_len", lambda v, c: at_least(1)(v) and v <= c.data.fut_len, "in 1..fut_len"),
    ("data.grid_lon_cells", at_least(1), "an integer >= 1"),
    ("data.grid_lanes", at_least(1), "an integer >= 1"),
    ("data.grid_cell_m", positive, "> 0 m"),
    ("data.lane_width_m", positive, "> 0 m"),
    ("data.lat_window_s", non_negative, ">= 0 s"),
    ("data.lat_offset_m", positive, "> 0 m"),
    ("data.lon_hist_s", positive, "> 0 s"),
    ("data.lon_fut_s", positive, "> 0 s"),
    ("data.braking_ratio", positive, "> 0"),
    ("data.shard_size", at_least(1), "an integer >= 1"),
    ("model.embed_dim", at_least(1), "an integer >= 1"),
    ("model.encoder_dim", at_least(1), "an integer >= 1"),
    ("model.num_heads", at_least(1), "an integer >= 1"),
    ("model.head_dim", at_least(1), "an integer >= 1"),
    ("model.decoder_dim", at_least(1), "an integer >= 1"),
    ("model.context_dim", at_least(1), "an integer >= 1"),
    ("model.context_layers", at_least(0), "an integer >= 0"),
    ("model.context_heads", at_least(1), "an integer >= 1"),
    ("model.context_ffn_dim", at_least(1), "an integer >= 1"),
    ("model.denoiser_hidden", lambda v, c: all(at_least(1)(h) for h in v), "integers >= 1"),
    ("model.time_embed_dim", at_least(1), "an integer >= 1"),
    ("model.omega_dim", at_least(1), "an integer >= 1"),
    ("model.position_scale_m", positive, "> 0 m"),
    (
        "model.cv_lookback_frames",
        lambda v, c: at_least(1)(v) and v < c.data.hist_len,
        "in 1..hist_len - 1",
    ),
    ("model.max_neighbours", at_least(1), "an integer >= 1"),
    ("diffusion.num_steps", at_least(1), "an integer >= 1"),
    ("diffusion.beta_start", lambda v, c: positive(v) and v < 1, "in (0, 1)"),
    (
        "diffusion.beta_end",
        lambda v, c: positive(v) and c.diffusion.beta_start <= v < 1,
        "in [beta_start, 1)",
    ),
    ("diffusion.scale_m", positive, "> 0 m"),
    ("diffusion.max_neighbours", at_least(1), "an integer >= 1"),
    ("diffusion.num_units", at_least(1), "an integer >= 1"),
    ("diffusion.train_units", at_least(2), "an integer >= 2"),
    (
        "diffusion.sampler_steps",
        lambda v, c: v is None or (at_least(1)(v) and v <= c.diffusion.num_steps),
        "null or in 1..num_steps",
    ),
    ("diffusion.eta", non_negative, ">= 0"),
    ("diffusion.clip_x0", optional(positive), "null or > 0"),
    _choice("diffusion.timestep_spacing", diffusion.TIMESTEP_SPACINGS),
    _choice("diffusion.prediction", diffusion.PREDICTIONS),
    ("train.batch_size", at_least(1), "an integer >= 1"),
    ("train.eval_batch_size", at_least(1), "an integer >= 1"),
    ("train.learning_rate", positive, "a finite number > 0"),
    _choice("train.lr_schedule", LR_SCHEDULES),
    ("train.warmup_steps", at_least(0), "an integer >= 0"),
    ("train.final_lr_fraction", fraction, "in [0, 1]"),
    ("train.weight_decay", non_negative, "a finite number >= 0"),
    ("train.grad_clip_norm", positive, "a finite number > 0"),
    ("train.mse_epochs", at_least(0), "an integer >= 0"),
    (
        "train.nll_epochs",
        lambda v, c: at_least(0)(v) and v + c.train.mse_epochs >= 1,
        "an integer >= 0, with mse_epochs + nll_epochs >= 1",
    ),
    ("train.traj_weight", non_negative, "a finite number >= 0"),
    ("train.maneuver_weight", non_negative, "a finite number >= 0"),
    ("train.eps_weight", non_negative, "a finite number >= 0"),
    ("train.nbr_weight", non_negative, "a finite number >= 0"),
    ("train.mirror_prob", fraction, "in [0, 1]"),
    ("train.log_every_steps", at_least(1), "an integer >= 1"),
    ("train.checkpoint_every_steps", at_least(1), "an integer >= 1"),
    ("train.keep_checkpoints", at_least(1), "an integer >= 1"),
    ("train.eval_every_epochs", at_least(1), "an integer >= 1"),
    ("train.val_max_batches", optional(at_least(1)), "null or an integer >= 1"),
    ("train.val_num_units", at_least(1), "an integer >= 1"),
    _choice("train.checkpoint_selection", CHECKPOINT_SELECTIONS),
    ("train.early_stopping_patience", optional(at_least(1)), "null or an integer >= 1"),
    _choice("train.early_stopping_against", EARLY_STOPPING_AGAINST),
    _choice("train.init_from_checkpoint", CHECKPOINT_KINDS),
    ("train.ema_decay", optional(lambda v, c: positive(v) and v < 1), "null or in (0, 1)"),
    ("train.data_readers", optional(at_least(1)), "null or an integer >= 1"),
]


def validate(cfg) -> None:
    """Raises a one-line :class:`InputError` naming the first key whose value breaks its rule.

    Args:
        cfg: a :class:`cdstraj_jax.config.Config`.
    """
    for key, rule, must_be in RULES:
        obj = cfg
        for part in key.split("."):
            obj = getattr(obj, part)
        if not rule(obj, cfg):
            raise InputError(None, f"config key '{key}': value {obj!r} (must be {must_be})")
