"""The configuration's frozen dataclasses: :class:`Config` and its sections.

Every size and switch of the project lives in one of these: :class:`DataConfig` (windowing),
:class:`ModelConfig` (the network), :class:`DiffusionConfig` (the schedule and sampling) and
:class:`TrainConfig` (the optimisation), gathered in :class:`Config`. Building, overriding and
saving them is :mod:`cdstraj_jax.config.overrides` and :mod:`cdstraj_jax.config.records`.
"""

from __future__ import annotations

import dataclasses

from cdstraj_jax.errors import InputError


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Windowing of track tables into samples (the CS-LSTM / STDAN protocol).

    Attributes:
        sample_hz: rate of the sample arrays, Hz (the paper: 5 Hz).
        hist_len: history frames including the current one (16 = 3 s at 5 Hz).
        fut_len: future frames (25 = 5 s at 5 Hz).
        base_hz: rate the tracks are resampled to before windowing; ``t0`` candidates are
            every ``t0_stride`` frames of this grid (10 Hz and stride 1: every NGSIM frame).
        t0_stride: stride between consecutive ``t0`` on the base grid.
        eval_t0_stride: the stride of the val and test splits (``None``: ``t0_stride``), so a
            cheap, strided training set can be scored on every frame as CS-LSTM scores.
        min_fut_len: fewest valid future frames a sample needs (shorter futures are masked).
        grid_lon_cells: longitudinal cells of the neighbour grid (13).
        grid_cell_m: longitudinal cell size, metres (15 ft = 4.572 m).
        grid_lanes: lanes of the neighbour grid (3: left, same, right).
        lane_width_m: lane width for the lateral-offset rule where lanes are unknown, metres.
        lat_window_s: a lane change within this many seconds of ``t0`` labels the sample.
        lat_offset_m: lateral displacement (agent frame) that counts as a lane change where
            lanes are unknown, metres.
        lon_hist_s: history span for the mean history speed, seconds.
        lon_fut_s: future span for the mean future speed, seconds.
        braking_ratio: mean future speed / mean history speed below this is "braking".
        split_fractions: train/val/test fractions of scenes.
        split_seed: seed of the deterministic scene split.
        split_scenes: explicit ``(("train", (scene, ...)), ("val", ...), ("test", ...))``;
            when set, every scene must be listed and the fractions are ignored.
        shard_size: samples per Parquet shard.
    """

    sample_hz: float = 5.0
    hist_len: int = 16
    fut_len: int = 25
    base_hz: float = 10.0
    t0_stride: int = 1
    eval_t0_stride: int | None = None
    min_fut_len: int = 1
    grid_lon_cells: int = 13
    grid_cell_m: float = 4.572
    grid_lanes: int = 3
    lane_width_m: float = 3.7
    lat_window_s: float = 4.0
    lat_offset_m: float = 1.85
    lon_hist_s: float = 3.0
    lon_fut_s: float = 5.0
    braking_ratio: float = 0.8
    split_fractions: tuple[float, float, float] = (0.7, 0.1, 0.2)
    split_seed: int = 0
    split_scenes: tuple | None = None
    shard_size: int = 4096

    @property
    def num_neighbours(self) -> int:
        return self.grid_lon_cells * self.grid_lanes

    @property
    def stride(self) -> int:
        """Base-grid frames per sample frame (2 for 10 Hz base and 5 Hz samples)."""
        ratio = self.base_hz / self.sample_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise InputError(None, f"data.base_hz {self.base_hz} is not a multiple of sample_hz")
        return int(round(ratio))


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of the CDSTraj network (``docs/architecture.md``, "Model").

    Defaults follow the STDAN / BAT lineage the paper builds on.

    Attributes:
        embed_dim: per-timestep state embedding ``F^t`` (eq. 1), 32.
        encoder_dim: ``D``, the hidden size of the shared encoder LSTM and of ``H``, ``S``, ``U``
            and the fused feature (64).
        num_heads: heads of the spatial, ST-fusion and confidence-fusion attentions (4).
        head_dim: width of one head (48); the gate maps ``num_heads * head_dim`` back to ``D``.
        decoder_dim: hidden size of the LSTM decoder (128).
        context_dim: width of the transformer context encoder ``C_encoder`` (128).
        context_layers: transformer layers of the context encoder (2).
        context_heads: heads of the context encoder (4).
        context_ffn_dim: feed-forward width of the context encoder (256).
        denoiser_hidden: hidden widths of the MLP noise estimator ``ε_θ`` (3 × 256).
        time_embed_dim: sinusoidal embedding width of the diffusion step ``δ`` (64).
        omega_dim: hidden width of ``Ω``, the K-units → neighbour-future map (128).
        leaky_slope: negative slope of the LeakyReLU of the state embedding (0.1, STDAN).
        position_scale_m: positions (metres) are divided by this before entering the network,
            and the decoder's means and deviations are multiplied by it on the way out.
        residual_to_cv: the decoder predicts the target's future as a residual to its
            constant-velocity extrapolation (otherwise as absolute agent-frame positions).
        residual_increments: the decoder's mean outputs are the residual's per-frame
            increments, summed along the future: ``μ_t = base_t + (s / F) Σ_{τ ≤ t} z_τ``, so a
            residual grows from zero at the present, as a velocity error does, rather than
            being free at every frame (``μ_t = base_t + s z_t``).
        cv_lookback_frames: history frames the constant-velocity extrapolations (of the
            target, and of the neighbours for the diffusion target) average the velocity over.
        max_neighbours: the nearest this many present neighbours (distance at their last
            history frame) of the 39 grid slots enter the network; the rest are ignored (on the
            NGSIM US-101 + Lankershim windows: median 7 occupied, 99th percentile 22, max 29).
        use_diffusion: the characterized-diffusion branch and the confidence feature fusion
            (ablation Model A switches it off).
        use_temporal_encoder: the shared LSTM (Model B: a per-step linear map instead).
        use_spatial_encoder: the target→neighbour attention (Model C: ``S = H_0``).
        use_st_fusion: the attention across history steps (Model D: ``U = S``).
        use_maneuver_decoder: maneuver heads and the 6-mode decoder (Model E: one mode).
    """

    embed_dim: int = 32
    encoder_dim: int = 64
    num_heads: int = 4
    head_dim: int = 48
    decoder_dim: int = 128
    context_dim: int = 128
    context_layers: int = 2
    context_heads: int = 4
    context_ffn_dim: int = 256
    denoiser_hidden: tuple[int, ...] = (256, 256, 256)
    time_embed_dim: int = 64
    omega_dim: int = 128
    leaky_slope: float = 0.1
    position_scale_m: float = 10.0
    residual_to_cv: bool = True
    residual_increments: bool = False
    cv_lookback_frames: int = 3
    max_neighbours: int = 24
    use_diffusion: bool = True
    use_temporal_encoder: bool = True
    use_spatial_encoder: bool = True
    use_st_fusion: bool = True
    use_maneuver_decoder: bool = True


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """The characterized diffusion of the neighbours' futures (``docs/architecture.md``).

    Attributes:
        schedule: beta schedule kind of :func:`cdstraj_jax.diffusion.make_schedule`.
        num_steps: ``Γ``, diffusion steps (100).
        beta_start: first beta (1e-4; linear, quadratic and sigmoid kinds).
        beta_end: last beta (5e-2).
        scale_m: a neighbour's future is diffused as its residual to its constant-velocity
            extrapolation divided by this, metres.
        max_neighbours: the nearest this many of the network's neighbours are diffused; the
            others still enter the spatial encoder (``≤ model.max_neighbours``).
        num_units: ``K``, units sampled per neighbour at inference (20).
        train_units: units sampled per neighbour in a training step (at least 2: their spread
            is a feature).
        sampler: ``"ddim"`` or ``"ddpm"``; the reverse process that makes the units, in
            training and (by default) at inference.
        sampler_steps: reverse steps of ``sampler`` (DDIM may skip; DDPM runs all
            ``num_steps``); ``None`` runs all ``num_steps``.
        eta: DDIM stochasticity (0: deterministic).
        clip_x0: the reverse step's implied ``x̂_0`` is clipped to ``±clip_x0`` (diffusion units,
            i.e. ``scale_m`` metres) at every step (:func:`cdstraj_jax.diffusion.clip_denoised`);
            ``None``: no clip, the exact sampler.
        timestep_spacing: which ``sampler_steps`` of the ``num_steps`` a strided sampler
            visits (:func:`cdstraj_jax.diffusion.inference_timesteps`): ``"trailing"`` (first
            step at ``Γ − 1``), ``"leading"`` (the DDIM paper's: first step at
            ``(S − 1)⌊Γ/S⌋``) or ``"linspace"``.
        prediction: what the noise estimator outputs (``diffusion.PREDICTIONS``): ``"eps"``
            (the paper's ``ε_θ``), ``"x0"`` (the clean residual futures) or ``"v"`` (Salimans
            & Ho's ``v = √ᾱ ε − √(1 − ᾱ) x_0``); the loss regresses that target and the sampler
            converts it to ``ε̂``.
    """

    schedule: str = "linear"
    num_steps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 5e-2
    scale_m: float = 5.0
    max_neighbours: int = 16
    num_units: int = 20
    train_units: int = 4
    sampler: str = "ddim"
    sampler_steps: int | None = 10
    eta: float = 0.0
    clip_x0: float | None = None
    timestep_spacing: str = "trailing"
    prediction: str = "eps"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation, the two training stages, checkpoints and logging.

    Attributes:
        data_dir: the sample directory (``cdstraj train --data`` overrides it).
        seed: seeds the parameters, the batch order, the augmentation and every step's key.
        batch_size: samples per step (split over the devices).
        eval_batch_size: samples per evaluation batch.
        learning_rate: peak AdamW learning rate.
        lr_schedule: ``"cosine"`` (linear warmup, cosine decay to ``final_lr_fraction``) or
            ``"constant"``.
        warmup_steps: linear warmup steps.
        final_lr_fraction: the cosine schedule's final rate as a fraction of the peak.
        weight_decay: AdamW's decoupled weight decay.
        grad_clip_norm: gradients are clipped to this global norm.
        mse_epochs: epochs of stage 1 (MSE on the true maneuver's mode), as CS-LSTM pre-trains.
        nll_epochs: epochs of stage 2 (bivariate-Gaussian NLL of the true maneuver's mode).
        traj_weight: weight of the stage's trajectory loss (MSE in m², NLL in nats).
        maneuver_weight: weight of the lateral + longitudinal maneuver cross-entropy.
        eps_weight: weight of the diffusion ε-loss.
        nbr_weight: weight of the MSE of Ω's neighbour futures (m²).
        mirror_prob: probability that a training sample is mirrored across its lateral axis
            (left/right swapped, :func:`cdstraj_jax.data.augment.mirror_batch`).
        log_every_steps: step metrics go to ``metrics.jsonl`` and TensorBoard this often.
        checkpoint_every_steps: a checkpoint every this many steps (and at every epoch end).
        keep_checkpoints: newest checkpoints kept (the best is kept apart).
        eval_every_epochs: validation every this many epochs (and after the last).
        val_max_batches: at most this many validation batches (None: the whole split).
        val_num_units: K diffusion units per neighbour during validation.
        best_metric: the validation metric (lower is better) that picks the best checkpoint.
        checkpoint_selection: how the best checkpoint (the one evaluated) is chosen: ``"val"``
            (the lowest ``best_metric`` on the validation split) or ``"last"`` (the newest
            epoch's: no held-out split picks it, as when the final model is trained on train +
            val, :func:`refit`). Under ``"last"`` a validation split is optional (it is still
            scored and logged if it has samples) and early stopping is refused.
        early_stopping_patience: stop after this many validations without a new best
            (None: never).
        early_stopping_per_stage: the patience counts only the current stage's
            validations, so every stage trains at least ``patience`` epochs (or all of its
            epochs) even when an earlier stage holds the best checkpoint; the best
            checkpoint is still the best over all validations.
        early_stopping_against: what a validation must beat to reset the patience count:
            ``"best"`` (the best so far over all stages) or ``"stage_best"`` (the best so far
            in its own stage, so an NLL stage that is still improving goes on training even
            while an MSE-stage checkpoint holds the best; the best checkpoint is still the best
            over all validations). A stage's first validation is always its best so far, so under
            ``"stage_best"`` the count restarts with every stage whatever
            ``early_stopping_per_stage`` says. A checkpoint that holds no stage best resumes
            without one, so its next validation restarts the count.
        tensorboard: also write TensorBoard event files.
        init_from: a training workdir whose best checkpoint's parameters start this run
            (fine-tuning, e.g. on NGSIM after SUMO pre-training); the optimizer and the step
            count start fresh. ``None``: parameters from ``seed``.
        init_from_checkpoint: which checkpoint of ``init_from`` starts this run: ``"best"``
            (the one its validation picked) or ``"last"`` (its final parameters: a pre-training
            whose validation picked an MSE-stage checkpoint still hands on a trained σ).
        ema_decay: keep an exponential moving average of the parameters with this decay
            (warmed up as ``min(decay, (1 + step) / (10 + step))``, the DDPM code's rule) and
            validate, keep as best and evaluate the average instead of the raw parameters, as
            diffusion models are evaluated (score_sde, DDPM: 0.9999 over ~10⁶ steps).
            ``None``: no average.
        data_readers: the readers each epoch's training data (the shards' row groups) is
            dealt to (``SampleDataset.batches(num_readers=...)``): every step's global batch is the
            rows of reader 0, then reader 1, …, ``batch_size / data_readers`` each, and process
            ``p`` of a multi-process run reads reader ``p``'s only. ``None``: one per process
            (``jax.process_count()``; 1 in a one-process run).
            A one-process run with ``data_readers=P`` visits the global batches of a
            ``P``-process run; a multi-process run takes only ``None`` or its process count.
    """

    data_dir: str | None = None
    seed: int = 0
    batch_size: int = 64
    eval_batch_size: int = 256
    learning_rate: float = 1e-3
    lr_schedule: str = "cosine"
    warmup_steps: int = 100
    final_lr_fraction: float = 0.05
    weight_decay: float = 1e-4
    grad_clip_norm: float = 1.0
    mse_epochs: int = 5
    nll_epochs: int = 5
    traj_weight: float = 1.0
    maneuver_weight: float = 1.0
    eps_weight: float = 1.0
    nbr_weight: float = 0.04
    mirror_prob: float = 0.0
    log_every_steps: int = 10
    checkpoint_every_steps: int = 500
    keep_checkpoints: int = 3
    eval_every_epochs: int = 1
    val_max_batches: int | None = None
    val_num_units: int = 4
    best_metric: str = "val_rmse_mean_m"
    checkpoint_selection: str = "val"
    early_stopping_patience: int | None = None
    early_stopping_per_stage: bool = True
    early_stopping_against: str = "best"
    tensorboard: bool = True
    init_from: str | None = None
    init_from_checkpoint: str = "best"
    ema_decay: float | None = None
    data_readers: int | None = None


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole configuration: data, model, diffusion and training sections."""

    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    diffusion: DiffusionConfig = DiffusionConfig()
    train: TrainConfig = TrainConfig()
    name: str = "default"
