"""The train step: its traced hyperparameters, the optimizer, the staged loss, one jitted step.

What a compiled train step depends on is structure only: the architecture (static in
:class:`~cdstraj_jax.models.cdstraj.Params`), the batch shapes, ``diffusion.train_units`` (a
shape), the sampler's structure, whether an average is kept (``TrainState.ema``), the kind of
learning-rate schedule (it shapes the optimizer state) and the mesh. Every number (the
learning-rate schedule's parameters, weight decay, the clip norm, the loss weights, the EMA
decay, the diffusion schedule's arrays, DDIM's η) is a leaf of :class:`Hyperparams`, a traced
argument of the step, and so is the stage (``"mse"`` or ``"nll"``: a traced flag that picks
the trajectory loss with ``lax.cond``), so one compilation trains both stages. The jitted step
is cached on the devices alone, so runs of another seed, learning rate, loss weight or
diffusion schedule in one process reuse its compilation::

    hp = hyperparams(cfg, total_steps)
    state, metrics = train_step("nll")(state, batch, base_key, hp)
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cdstraj_jax import diffusion
from cdstraj_jax.config import Config
from cdstraj_jax.errors import InputError
from cdstraj_jax.models import cdstraj as model
from cdstraj_jax.training import distributed, losses
from cdstraj_jax.training.state import TrainState, ema_decay_at, ema_update

STAGES = ("mse", "nll")
"""The two training stages (``train.mse_epochs``, then ``train.nll_epochs``)."""
LR_SCHEDULES = ("cosine", "constant")
"""The ``train.lr_schedule`` values."""
TRACE_COUNTS = {"train_step": 0}
"""How often the train step's body was traced (a test proves that a second seed does not)."""


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "learning_rate",
        "warmup_steps",
        "decay_steps",
        "final_lr_fraction",
        "weight_decay",
        "grad_clip_norm",
        "traj_weight",
        "maneuver_weight",
        "eps_weight",
        "nbr_weight",
        "ema_decay",
        "schedule",
        "sampler",
    ],
    meta_fields=["lr_schedule", "train_units"],
)
@dataclasses.dataclass(frozen=True)
class Hyperparams:
    """Everything a train step needs that is not in its state or batch (a PyTree).

    The numbers are ``[]`` float32 leaves, traced; ``lr_schedule`` and ``train_units`` are
    static metadata (the optimizer state's layout, a shape). Built by :func:`hyperparams`.

    Attributes:
        learning_rate: the peak AdamW learning rate (``train.learning_rate``).
        warmup_steps: linear warmup steps, ``min(train.warmup_steps, total − 1)``.
        decay_steps: the cosine schedule's end, ``max(total, 1)`` steps.
        final_lr_fraction: the cosine schedule's final rate as a fraction of the peak.
        weight_decay: AdamW's decoupled weight decay.
        grad_clip_norm: gradients are clipped to this global norm.
        traj_weight, maneuver_weight, eps_weight, nbr_weight: the loss weights of
            :func:`make_loss_fn`.
        ema_decay: the moving average's decay cap (:func:`ema_decay_at`), or None (no average).
        schedule: the diffusion schedule the ε-loss and the units use.
        sampler: the sampler of the training units (its numeric fields are leaves).
        lr_schedule: ``"cosine"`` (:func:`learning_rate_at`) or ``"constant"``.
        train_units: ``K`` units per neighbour in a step.
    """

    learning_rate: jax.Array
    warmup_steps: jax.Array
    decay_steps: jax.Array
    final_lr_fraction: jax.Array
    weight_decay: jax.Array
    grad_clip_norm: jax.Array
    traj_weight: jax.Array
    maneuver_weight: jax.Array
    eps_weight: jax.Array
    nbr_weight: jax.Array
    ema_decay: jax.Array | None
    schedule: diffusion.Schedule
    sampler: diffusion.Sampler
    lr_schedule: str = "cosine"
    train_units: int = 2


def hyperparams(cfg: Config, total_steps: int) -> Hyperparams:
    """The :class:`Hyperparams` of a run of ``total_steps`` steps under ``cfg``.

    Raises:
        InputError: an unknown ``train.lr_schedule``, or a bad diffusion schedule or sampler
            (named by config key).
    """
    tc = cfg.train
    if tc.lr_schedule not in LR_SCHEDULES:
        raise InputError(None, f"train.lr_schedule: unknown value {tc.lr_schedule!r}")
    f32 = np.float32
    return Hyperparams(
        learning_rate=f32(tc.learning_rate),
        warmup_steps=f32(min(tc.warmup_steps, max(total_steps - 1, 0))),
        decay_steps=f32(max(total_steps, 1)),
        final_lr_fraction=f32(tc.final_lr_fraction),
        weight_decay=f32(tc.weight_decay),
        grad_clip_norm=f32(tc.grad_clip_norm),
        traj_weight=f32(tc.traj_weight),
        maneuver_weight=f32(tc.maneuver_weight),
        eps_weight=f32(tc.eps_weight),
        nbr_weight=f32(tc.nbr_weight),
        ema_decay=None if tc.ema_decay is None else f32(tc.ema_decay),
        schedule=model.default_schedule(cfg),
        sampler=model.default_sampler(cfg),
        lr_schedule=tc.lr_schedule,
        train_units=cfg.diffusion.train_units,
    )


def learning_rate_at(hp: Hyperparams, count: jax.Array) -> jax.Array:
    """The learning rate of optimizer step ``count`` (from 0): a linear warmup from 0 to the
    peak ``η`` over ``W`` steps, then a cosine decay to ``α η`` at step ``D``::

        lr(c) = η c / W                                         c < W
        lr(c) = η ((1 − α) · ½ (1 + cos(π min(c − W, D − W) / (D − W))) + α)   c ≥ W

    ``optax.warmup_cosine_decay_schedule(0, η, W, D, α η)``, written with traced ``η``,
    ``W``, ``D`` and ``α`` (optax's needs Python numbers); ``"constant"`` is ``η``.
    """
    if hp.lr_schedule == "constant":
        return hp.learning_rate
    c = jnp.asarray(count, jnp.float32)
    peak, w, d, alpha = hp.learning_rate, hp.warmup_steps, hp.decay_steps, hp.final_lr_fraction
    warm = (0.0 - peak) * (1.0 - jnp.clip(c, 0.0, w) / jnp.maximum(w, 1.0)) + peak
    cosine = 0.5 * (1.0 + jnp.cos(jnp.pi * jnp.minimum(c - w, d - w) / (d - w)))
    return jnp.where(c < w, warm, peak * ((1.0 - alpha) * cosine + alpha))


def optimizer(hp: Hyperparams) -> optax.GradientTransformation:
    """AdamW behind global-norm clipping, at :func:`learning_rate_at` (traced numbers welcome:
    the train step builds it from its traced ``hp``)."""
    lr = (
        hp.learning_rate
        if hp.lr_schedule == "constant"
        else functools.partial(learning_rate_at, hp)
    )
    return optax.chain(
        optax.clip_by_global_norm(hp.grad_clip_norm),
        optax.adamw(lr, weight_decay=hp.weight_decay),
    )


def make_optimizer(cfg: Config, total_steps: int) -> optax.GradientTransformation:
    """The optimizer of a run (:func:`optimizer` of :func:`hyperparams`): what its state is
    initialised and restored with.

    Raises:
        InputError: an unknown ``train.lr_schedule``.
    """
    return optimizer(hyperparams(cfg, total_steps))


def stage_of_epoch(cfg: Config, epoch: int) -> str:
    """The stage epoch ``epoch`` (from 0) trains: ``"mse"`` for the first ``train.mse_epochs``."""
    return "mse" if epoch < cfg.train.mse_epochs else "nll"


def make_loss_fn(weights, stage):
    """``loss_fn(outputs, batch) -> (loss, parts)`` for a stage (``"mse"`` or ``"nll"``, or a
    traced ``[]`` bool, true for NLL: :func:`~cdstraj_jax.training.losses.stage_trajectory_loss`).

    ``loss = w_traj · (MSE | NLL of the true maneuver's mode) + w_maneuver · CE(lat, lon)
    + w_eps · ε-loss + w_nbr · MSE(Ω's neighbour futures)``; every term a masked mean.

    Args:
        weights: where the four weights are read: a :class:`Hyperparams` (traced) or a
            :class:`~cdstraj_jax.config.Config` (its ``train`` section).
        stage: a :data:`STAGES` entry, or the traced flag.
    """
    if isinstance(stage, str) and stage not in STAGES:
        raise ValueError(stage)
    w = weights.train if isinstance(weights, Config) else weights

    def loss_fn(out: model.Outputs, batch: dict):
        parts = losses.loss_terms(out, batch)
        if isinstance(stage, str):
            traj = parts["mse"] if stage == "mse" else parts["nll"]
        else:
            traj = losses.stage_trajectory_loss(stage, out, batch)
        total = w.traj_weight * traj
        if "maneuver_ce" in parts:
            total = total + w.maneuver_weight * parts["maneuver_ce"]
        if "eps" in parts:
            total = total + w.eps_weight * parts["eps"]
        if "nbr_mse" in parts:
            total = total + w.nbr_weight * parts["nbr_mse"]
        return total, parts

    return loss_fn


def make_mesh(devices=None) -> Mesh:
    """A 1-D data-parallel mesh (axis ``data``) over ``devices`` (default: every process's,
    :func:`~cdstraj_jax.training.distributed.global_devices`)."""
    return Mesh(np.asarray(distributed.global_devices() if devices is None else devices), ("data",))


def step(
    state: TrainState,
    batch: dict,
    base_key: jax.Array,
    hp: Hyperparams,
    *,
    stage,
    opt: optax.GradientTransformation | None = None,
):
    """One optimizer step of ``stage`` (a :data:`STAGES` entry, or a traced ``[]`` bool, true
    for NLL): ``(state, metrics)``, pure.

    The step's key is ``fold_in(base_key, state.step)``. An update is accepted only if the
    loss, the gradient and every new parameter are finite; otherwise the state stays as it
    was (``metrics["finite"]`` is false), so nothing non-finite is ever saved.

    Args:
        opt: the optimizer; by default :func:`optimizer` of ``hp``.
    """
    TRACE_COUNTS["train_step"] += 1
    loss_fn = make_loss_fn(hp, stage)
    opt = optimizer(hp) if opt is None else opt
    key = jax.random.fold_in(base_key, state.step)

    def objective(params):
        out = model.apply(
            params,
            batch,
            key=key,
            train=True,
            schedule=hp.schedule,
            sampler=hp.sampler,
            num_units=hp.train_units,
        )
        return loss_fn(out, batch)

    (loss, parts), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = state.ema
    if ema is not None:
        ema = ema_update(ema, params, ema_decay_at(hp.ema_decay, state.step))
    gnorm = optax.tree.norm(grads)
    new = TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema=ema)
    finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
    for leaf in jax.tree.leaves(params):
        finite &= jnp.all(jnp.isfinite(leaf))
    new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, state)
    metrics = {"loss": loss, "grad_norm": gnorm, "finite": finite, **parts}
    return new, metrics


def _staged(state, batch, base_key, hp, nll_stage):
    return step(state, batch, base_key, hp, stage=nll_stage)


@functools.lru_cache(maxsize=16)
def _jitted(devices: tuple | None):
    if devices is None:
        return jax.jit(_staged, donate_argnums=0)
    mesh = make_mesh(devices)
    replicated = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))
    return jax.jit(
        _staged,
        in_shardings=(replicated, data, replicated, replicated, replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
    )


def train_step(stage: str, mesh: Mesh | None = None):
    """The jitted :func:`step` ``(state, batch, base_key, hp) -> (state, metrics)`` of
    ``stage``. Both stages run one compiled program, one per mesh in a process: the stage
    is a traced argument.

    With a mesh the batch is split over its ``data`` axis and the state and ``hp``
    replicated (GSPMD inserts the gradient all-reduce); the state is donated.
    """
    if stage not in STAGES:
        raise ValueError(stage)
    fn = _jitted(None if mesh is None else tuple(mesh.devices.flat))
    nll_stage = np.bool_(stage == "nll")

    def staged(state: TrainState, batch: dict, base_key: jax.Array, hp: Hyperparams):
        return fn(state, batch, base_key, hp, nll_stage)

    return staged


def replicated(devices: tuple) -> NamedSharding:
    """Where a run's state and hyperparameters live: replicated over the mesh of ``devices``
    (a mesh of one device on one device). A fresh, a restored and a placed state all reach
    the jitted step with this one committed sharding, so they share its compilation; an
    unplaced state would compile the step again."""
    return NamedSharding(make_mesh(devices), P())


def place(tree, devices: tuple):
    """``tree`` (a :class:`TrainState` or :class:`Hyperparams`) placed as the training loop
    and :func:`compiled_steps`' steps hold it (:func:`replicated`)."""
    return distributed.replicate(tree, replicated(devices))


def compiled_steps(cfg: Config, total_steps: int, devices: tuple) -> tuple:
    """``(optimizer, mesh, {stage: step})`` of a run: its optimizer, its mesh (None on one
    device) and each stage's :func:`train_step` bound to the run's :func:`hyperparams`
    (placed with :func:`replicated`), as ``step(state, batch, base_key)`` of a state placed
    by :func:`place`. The compiled steps are shared by every config of the same
    structure, and with the training loop's."""
    mesh = make_mesh(devices) if len(devices) > 1 else None
    hp = place(hyperparams(cfg, total_steps), devices)
    return optimizer(hp), mesh, {s: bound_step(s, hp, mesh) for s in STAGES}


def bound_step(stage: str, hp: Hyperparams, mesh: Mesh | None = None):
    """:func:`train_step` of ``stage`` with ``hp`` bound: ``step(state, batch, base_key)``."""
    fn = train_step(stage, mesh)

    def bound(state: TrainState, batch: dict, base_key: jax.Array):
        return fn(state, batch, base_key, hp)

    return bound


def make_train_step(
    cfg: Config, opt: optax.GradientTransformation, stage: str, mesh: Mesh | None = None
):
    """A jitted ``step(state, batch, base_key)`` closed over one config and optimizer, as the
    benchmark scripts lower it; compiled per call. :func:`train` uses :func:`train_step`,
    compiled once per structure."""
    if stage not in STAGES:
        raise ValueError(stage)
    hp = hyperparams(cfg, 1)  # its loss weights, schedule, sampler and EMA decay; not its rate
    fn = functools.partial(step, hp=hp, stage=stage, opt=opt)
    if mesh is None:
        return jax.jit(fn, donate_argnums=0)
    replicated, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    return jax.jit(
        fn,
        in_shardings=(replicated, data, replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
    )
