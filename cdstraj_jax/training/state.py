"""The training state: parameters, optimizer state, step count and the parameters' average.

A :class:`TrainState` is a PyTree (what the train step takes and returns, and what a
checkpoint holds); :func:`init_state` makes a run's first one from ``key(train.seed)``, and
:func:`ema_update` is the moving average the step keeps where ``train.ema_decay`` is set.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax

from cdstraj_jax.config import Config
from cdstraj_jax.errors import InputError
from cdstraj_jax.models import cdstraj as model


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["step", "params", "opt_state", "ema"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class TrainState:
    """The whole training state (a PyTree).

    Attributes:
        step: ``[]`` int32, optimizer steps taken.
        params: the model's :class:`~cdstraj_jax.models.cdstraj.Params`, as the optimizer
            moves them.
        opt_state: optax state.
        ema: the exponential moving average of ``params`` (:func:`ema_update`) when
            ``train.ema_decay`` is set, else None (no leaves, so checkpoints of runs without
            it keep their layout).
    """

    step: jax.Array
    params: model.Params
    opt_state: optax.OptState
    ema: model.Params | None = None

    @property
    def eval_params(self) -> model.Params:
        """The parameters that are validated, kept as the best and evaluated: the average when
        there is one."""
        return self.params if self.ema is None else self.ema


def ema_decay_at(decay: float | jax.Array, step: jax.Array) -> jax.Array:
    """The averaging weight of step ``step`` (the count of updates so far, from 0):
    ``min(decay, (1 + step) / (10 + step))``.

    The warm-up is ``tf.train.ExponentialMovingAverage``'s ``num_updates`` rule (the DDPM
    code's): with a constant ``decay`` the average of a short run would stay close to the
    initial parameters (at 0.999 it weighs them ``0.999**1608 ≈ 20 %`` after 1,608 steps).
    """
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


def ema_update(ema: model.Params, params: model.Params, decay: jax.Array) -> model.Params:
    """``ema ← decay · ema + (1 − decay) · params`` (Polyak averaging, as score_sde keeps its
    ``params_ema``), with ``optax.incremental_update``."""
    state = optax.incremental_update(params.state, ema.state, step_size=1.0 - decay)
    return dataclasses.replace(ema, state=state)


def init_state(cfg: Config, optimizer: optax.GradientTransformation) -> TrainState:
    """Fresh parameters (from ``key(train.seed)``) and optimizer state.

    Raises:
        InputError: ``train.ema_decay`` is outside ``(0, 1)`` (before any work).
    """
    decay = cfg.train.ema_decay
    if decay is not None and not 0.0 < decay < 1.0:
        raise InputError(None, f"train.ema_decay: {decay!r} is not in (0, 1)")
    init_key = jax.random.fold_in(jax.random.key(cfg.train.seed), 1_000_003)
    params = model.init(init_key, cfg)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=optimizer.init(params),
        ema=None if decay is None else copy(params),
    )


def with_params(
    state: TrainState, params: model.Params, optimizer: optax.GradientTransformation
) -> TrainState:
    """``state`` restarted from ``params``: a fresh optimizer state, and the average (if the
    state keeps one) starting from them too."""
    return TrainState(
        step=state.step,
        params=params,
        opt_state=optimizer.init(params),
        ema=None if state.ema is None else copy(params),
    )


def copy(tree):
    """A copy of a state (or parameters) on its devices: the train step donates its state, so
    a state that must outlive a step, or a second field with the same values, is a copy."""
    return jax.tree.map(jnp.copy, tree)
