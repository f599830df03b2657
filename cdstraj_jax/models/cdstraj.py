"""The CDSTraj network's functional surface: ``init``, ``apply``, ``predict``, ``Params``.

The network is a Flax NNX module (:class:`~cdstraj_jax.models.network.CDSTraj`); the surface
is functional. ``init`` builds the module once and splits it into its parameter state, which
:class:`Params` carries together with the (static) :class:`Architecture`; ``apply`` and
``predict`` merge that state into a module inside whatever transformation runs them (``jit``,
``grad``, ``vmap``) and are pure functions of ``(params, batch, key, schedule, sampler)``.

Only the architecture is static. The schedule (a :class:`~cdstraj_jax.diffusion.Schedule`)
and the sampler's numeric fields (DDIM's η) are traced arguments, so one compiled program
scores any schedule of the model's ``Γ`` and any η, and a stack of schedules can be
``vmap``-ped through it. ``K`` (``num_units``) and the sampler's structure (DDPM or DDIM, its
steps) are static: they are shapes and loop lengths. A run's own choices are
:func:`default_schedule` and :func:`default_sampler` of its config. See
``docs/architecture.md`` ("Model") for the equations.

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
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cdstraj_jax import diffusion
from cdstraj_jax.config import Config
from cdstraj_jax.errors import InputError
from cdstraj_jax.models.network import Architecture, CDSTraj, _check
from cdstraj_jax.models.outputs import Outputs

INFERENCE_KEYS = ("hist", "hist_mask", "nbr_hist", "nbr_hist_mask", "nbr_id")
"""Batch arrays the network reads at inference."""
TRAIN_KEYS = INFERENCE_KEYS + ("nbr_fut", "nbr_fut_mask", "sample_mask")
"""Batch arrays the network reads in training (the ε-loss needs the neighbours' futures)."""
LOSS_KEYS = ("fut", "fut_mask", "lat_maneuver", "lon_maneuver")
"""Further batch arrays the losses read."""

TRACE_COUNTS = {"predict": 0}
"""How often :func:`predict`'s jitted body was traced (a test proves no recompile)."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["state"], meta_fields=["arch"])
@dataclasses.dataclass(frozen=True)
class Params:
    """The network's parameters: an ``nnx.State`` PyTree plus the static architecture.

    A PyTree whose leaves are the parameter arrays (``optax`` updates it, ``jax.grad``
    differentiates it); ``arch`` is static metadata, so a jitted function of ``Params``
    recompiles only for another architecture, never for another seed or training key. The
    parameters of several runs of one architecture stack into one ``Params`` with a leading
    member axis (an ensemble).

    Attributes:
        state: the ``nnx.Param`` state of :class:`~cdstraj_jax.models.network.CDSTraj`.
        arch: the architecture it was built with.
    """

    state: Any
    arch: Architecture


# --------------------------------------------------------------------------------------------
# A run's sampling defaults.
# --------------------------------------------------------------------------------------------


def default_schedule(config: Config) -> diffusion.Schedule:
    """The diffusion schedule of ``config.diffusion`` (the one a run trains with).

    Raises:
        InputError: an unknown schedule kind or bad parameters (named by config key).
    """
    dc = config.diffusion
    kw = {} if dc.schedule == "cosine" else {"beta_start": dc.beta_start, "beta_end": dc.beta_end}
    try:
        return diffusion.make_schedule(dc.schedule, dc.num_steps, **kw)
    except (ValueError, TypeError) as e:
        raise InputError(None, f"diffusion.schedule {dc.schedule!r}: {e}") from None


def default_sampler(config: Config):
    """The sampler of ``config.diffusion`` (``sampler``, ``sampler_steps``, ``eta``,
    ``timestep_spacing``): what a run trains its units with and predicts with by default.

    Raises:
        InputError: an unknown sampler or a bad option (named by config key).
    """
    dc = config.diffusion
    try:
        sampler = diffusion.sampler_from_name(
            dc.sampler,
            steps=dc.sampler_steps,
            eta=dc.eta if dc.sampler == "ddim" else 0.0,
            spacing=dc.timestep_spacing,
        )
        sampler.timesteps(dc.num_steps)
    except ValueError as e:
        raise InputError(None, f"diffusion.sampler {dc.sampler!r}: {e}") from None
    return sampler


def default_sampling(config: Config, *, train: bool = False) -> dict:
    """``{"schedule", "sampler", "num_units"}``: how a run samples its units, as keyword
    arguments of :func:`apply` and :func:`predict` (``diffusion.train_units`` in training,
    ``diffusion.num_units`` otherwise)::

        out = predict(params, batch, key, **default_sampling(config))
    """
    dc = config.diffusion
    return {
        "schedule": default_schedule(config),
        "sampler": default_sampler(config),
        "num_units": dc.train_units if train else dc.num_units,
    }


# --------------------------------------------------------------------------------------------
# Building.
# --------------------------------------------------------------------------------------------


def architecture(config_or_arch: Config | Architecture) -> Architecture:
    """``config_or_arch`` itself if it is an :class:`Architecture`, else that of the config.

    Raises:
        InputError: an inconsistent model config (named by key).
    """
    arch = (
        config_or_arch
        if isinstance(config_or_arch, Architecture)
        else Architecture.of(config_or_arch)
    )
    try:
        _check(arch)
    except ValueError as e:
        raise InputError(None, str(e)) from None
    return arch


def build(key: jax.Array, config: Config | Architecture) -> CDSTraj:
    """The NNX module itself, for NNX-style use (``nnx.split`` it to get :class:`Params`)."""
    return CDSTraj(architecture(config), rngs=nnx.Rngs(params=key))


@functools.lru_cache(maxsize=64)
def graphdef(arch: Architecture) -> nnx.GraphDef:
    """The (static) NNX graph definition of the network for ``arch`` (no allocation)."""
    abstract = nnx.eval_shape(lambda: CDSTraj(arch, rngs=nnx.Rngs(params=0)))
    gd, _ = nnx.split(abstract)
    return gd


def init(key: jax.Array, config: Config | Architecture) -> Params:
    """Initial parameters.

    Args:
        key: a PRNG key (``jax.random.key``).
        config: a run's config, or its :class:`Architecture`.

    Returns:
        :class:`Params`. ``jax.eval_shape(lambda k: init(k, config), key)`` gives their shapes
        without allocating.
    """
    arch = architecture(config)
    _, state = nnx.split(build(key, arch))
    return Params(state=state, arch=arch)


def param_count(params: Params) -> int:
    """Total number of parameter scalars (works on ``jax.eval_shape`` outputs too)."""
    return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(params)))


def module(params: Params) -> CDSTraj:
    """The NNX module holding ``params`` (for use inside a transformation)."""
    return nnx.merge(graphdef(params.arch), params.state)


def model_inputs(batch: dict, *, train: bool = False) -> dict[str, jax.Array]:
    """The arrays of a (numpy) batch the network reads, as JAX arrays (drops strings etc.)."""
    keys = TRAIN_KEYS if train else INFERENCE_KEYS
    missing = [k for k in keys if k not in batch and k != "sample_mask"]
    if missing:
        raise InputError(None, f"batch lacks {missing} (needed {'in training' if train else ''})")
    return {k: jnp.asarray(batch[k]) for k in keys if k in batch}


# --------------------------------------------------------------------------------------------
# Running.
# --------------------------------------------------------------------------------------------


def apply(
    params: Params,
    batch: dict,
    *,
    key: jax.Array,
    train: bool,
    schedule: diffusion.Schedule | None = None,
    sampler: diffusion.Sampler | None = None,
    num_units: int | None = None,
    return_units: bool = False,
) -> Outputs:
    """Runs the network: a pure function of ``(params, batch, key, schedule, sampler)``.

    Args:
        params: from :func:`init`.
        batch: a batch dict (``SampleDataset.batches``); reads :data:`INFERENCE_KEYS`, and
            :data:`TRAIN_KEYS` when ``train``.
        key: PRNG key for the diffusion (split into the ε-loss key and the units' key).
        train: the training path (ε-loss on the true neighbour futures) or inference.
        schedule: the diffusion schedule, of the model's ``Γ`` steps (traced; a run's own is
            :func:`default_schedule`). Needed unless the model has no diffusion branch.
        sampler: how the units are sampled, e.g. ``diffusion.DDIM(steps=10)``
            (:func:`default_sampler` is a run's own). Needed with the diffusion branch.
        num_units: ``K`` units per neighbour (static). Needed with the diffusion branch.
        return_units: also return the K units (``Outputs.nbr_units``).

    Returns:
        :class:`~cdstraj_jax.models.outputs.Outputs`.

    Raises:
        TypeError: the diffusion branch without a schedule, sampler or ``num_units``.
        ValueError: a schedule of another ``Γ`` than the model's.
    """
    return module(params)(
        batch,
        key,
        train=train,
        schedule=schedule,
        sampler=sampler,
        num_units=num_units,
        return_units=return_units,
    )


@functools.partial(jax.jit, static_argnames=("sampler_static", "num_units", "return_units"))
def _predict(
    params, batch, key, schedule, sampler_dynamic, *, sampler_static, num_units, return_units
):
    TRACE_COUNTS["predict"] += 1
    return apply(
        params,
        batch,
        key=key,
        train=False,
        schedule=schedule,
        sampler=diffusion.merge_static(sampler_dynamic, sampler_static),
        num_units=num_units,
        return_units=return_units,
    )


def predict(
    params: Params,
    batch: dict,
    key: jax.Array,
    *,
    schedule: diffusion.Schedule | None = None,
    sampler: diffusion.Sampler | None = None,
    num_units: int | None = None,
    return_units: bool = False,
) -> Outputs:
    """Jitted inference (``apply(train=False)``): ``K`` units per neighbour, the 6 modes.

    Compiled once per architecture, batch shape, ``K`` and sampler structure; another batch of
    the same shape, other parameters (another seed), another schedule of the same ``Γ`` or
    another η reuse the compilation. Arguments as :func:`apply`.
    """
    sampler_dynamic, sampler_static = diffusion.split_sampler(sampler)
    return _predict(
        params,
        model_inputs(batch),
        key,
        schedule,
        sampler_dynamic,
        sampler_static=sampler_static,
        num_units=None if num_units is None else int(num_units),
        return_units=return_units,
    )
