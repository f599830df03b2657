"""Ensembles of trained runs: the members' parameters stacked, one jitted prediction.

An ensemble of ``E`` runs of one architecture (typically the seeds of a recipe) is a single
PyTree whose parameter leaves carry a leading member axis ``[E, ...]``. Its prediction maps
:func:`cdstraj_jax.models.cdstraj.apply`, written for one model, over that axis under one
``jit``, with one compilation: ``vmap`` (the members together, the way the model's ``K``
diffusion units are) or ``lax.map`` (one after another in the same program). ``vmap`` is the
default on accelerators, ``lax.map`` on the CPU, where one member already keeps the cores
busy and ``vmap``'s larger operands made it about 20 % slower (docs/benchmarks.md). Both give
the same predictions.

What an ensemble predicts (deep ensembles; Lakshminarayanan et al., 2017):

* **the point**, which RMSE, ADE and FDE score, is the mean of the members' points,
  ``ŷ = (1/E) Σ_e ŷ_e`` (each ``ŷ_e`` is the member's most probable mode, or its mixture
  mean under ``point="mean"``). By Jensen each window's squared error is then at most the
  members' mean one, lower by their spread ``(1/E) Σ_e |ŷ_e − ŷ|²``.
* **the distribution**, which NLL scores, is the uniform mixture of the members' mixtures,
  ``p(y) = (1/E) Σ_e Σ_m P_e(m) N₂(y | μ_em, Σ_em)``: ``E · M`` components with
  ``log P = log P_e(m) − log E`` (:func:`pool`). Its mixture mean is the mean of the members'
  mixture means, so under ``point="mean"`` the two views agree.
* **the maneuver** is the argmax of the members' mean class probabilities.

Every member is predicted with the same key, the key its own ``cdstraj evaluate --seed S``
draws with, so member ``e`` inside an ensemble predicts what it predicts alone (common random
numbers). The neighbours' minADE/minFDE are not reported for an ensemble: a minimum over the
pooled ``E · K`` units is not comparable with one model's minimum over ``K``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cdstraj_jax import diffusion
from cdstraj_jax.errors import InputError
from cdstraj_jax.models import cdstraj as model

STRATEGIES = ("vmap", "map")
"""How :func:`predict_members` maps over the members: ``jax.vmap`` or ``jax.lax.map``."""

TRACE_COUNTS = {"predict_members": 0}
"""How often :func:`predict_members`' jitted body was traced (a test proves no recompile)."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["runs"])
@dataclasses.dataclass(frozen=True)
class Ensemble:
    """The members of an ensemble, stacked (a PyTree).

    Attributes:
        params: :class:`~cdstraj_jax.models.cdstraj.Params` whose leaves are ``[E, ...]``,
            of the members' one architecture.
        runs: the members' workdirs, in member order (static metadata).
    """

    params: model.Params
    runs: tuple[str, ...]

    @property
    def size(self) -> int:
        """``E``, the number of members."""
        return len(self.runs)

    @property
    def arch(self) -> model.Architecture:
        """The members' architecture."""
        return self.params.arch


def stack(members: Sequence[model.Params], runs: Sequence[str | os.PathLike]) -> Ensemble:
    """Stacks the members' parameters into one :class:`Ensemble`.

    Args:
        members: each member's parameters (from :func:`cdstraj_jax.evaluation.evaluate.load_run`).
        runs: their workdirs, for the record and for error messages.

    Raises:
        InputError: fewer than two members, or a member of another architecture (named by
            the first field that differs).
    """
    runs = tuple(os.fspath(r) for r in runs)
    if len(members) < 2 or len(members) != len(runs):
        raise InputError(None, f"an ensemble needs two runs or more, got {len(members)}")
    first = members[0].arch
    for p, run in zip(members[1:], runs[1:], strict=True):
        if p.arch != first:
            key, a, b = _first_difference(first, p.arch)
            raise InputError(
                run,
                f"{key} = {b!r}, but the ensemble's first run {runs[0]} has {a!r}: members "
                "must share one architecture",
            )
    # Params carry only the architecture as static metadata, so every ensemble of one
    # architecture and size is the same program, whichever runs (seeds, recipes) it holds.
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *[p.state for p in members])
    return Ensemble(params=model.Params(state=stacked, arch=first), runs=runs)


def _first_difference(a, b, prefix: str = "") -> tuple[str, object, object]:
    """The dotted name and the two values of the first field where dataclasses differ."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x != y:
            if dataclasses.is_dataclass(x):
                return _first_difference(x, y, f"{prefix}{f.name}.")
            return f"{prefix}{f.name}", x, y
    raise AssertionError("no difference")


def default_strategy() -> str:
    """The faster :data:`STRATEGIES` entry for the default backend: ``map`` on the CPU
    (measured on 2 cores, docs/benchmarks.md), ``vmap`` on an accelerator, whose parallelism a
    single member's batch need not fill."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


@functools.partial(
    jax.jit,
    static_argnames=("sampler_static", "num_units", "return_units", "strategy"),
)
def _predict_members(
    params,
    batch,
    key,
    schedule,
    sampler_dynamic,
    *,
    sampler_static,
    num_units,
    return_units,
    strategy,
):
    TRACE_COUNTS["predict_members"] += 1
    one = functools.partial(
        model.apply,
        batch=batch,
        key=key,
        train=False,
        schedule=schedule,
        sampler=diffusion.merge_static(sampler_dynamic, sampler_static),
        num_units=num_units,
        return_units=return_units,
    )
    if strategy == "map":
        return jax.lax.map(one, params)
    return jax.vmap(one)(params)


def predict_members(
    ensemble: Ensemble,
    batch: dict,
    key: jax.Array,
    *,
    schedule=None,
    sampler=None,
    num_units: int | None = None,
    return_units: bool = False,
    strategy: str | None = None,
) -> model.Outputs:
    """Every member's prediction of ``batch``, in one jitted program.

    Arguments as :func:`cdstraj_jax.models.cdstraj.predict`; every member uses ``key`` and
    the same schedule and sampler.
    ``strategy`` is a :data:`STRATEGIES` entry (``None``: :func:`default_strategy`); it
    changes the speed, not the predictions.

    Returns:
        :class:`~cdstraj_jax.models.cdstraj.Outputs` with a leading member axis on every
        array (``mu``: ``[E, B, M, F, 2]`` metres, ``mode_log_probs``: ``[E, B, M]``, ...).
    """
    strategy = default_strategy() if strategy is None else strategy
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy {strategy!r}: one of {', '.join(STRATEGIES)}")
    # Only the parameters are traced: the members' names are not part of the program, so
    # another ensemble of the same architecture and size reuses the compilation.
    sampler_dynamic, sampler_static = diffusion.split_sampler(sampler)
    return _predict_members(
        ensemble.params,
        model.model_inputs(batch),
        key,
        schedule,
        sampler_dynamic,
        sampler_static=sampler_static,
        num_units=None if num_units is None else int(num_units),
        return_units=return_units,
        strategy=strategy,
    )


def member(outputs: model.Outputs, e: int) -> model.Outputs:
    """Member ``e``'s :class:`~cdstraj_jax.models.cdstraj.Outputs` of a stacked prediction."""
    return jax.tree.map(lambda x: x[e], outputs)


def _log_mean(log_p: jax.Array) -> jax.Array:
    """``log (1/E) Σ_e exp(log_p[e])`` over the leading axis."""
    return jax.nn.logsumexp(log_p, axis=0) - jnp.log(log_p.shape[0])


def pool(outputs: model.Outputs) -> model.Outputs:
    """The ensemble's predictive distribution: the uniform mixture of the members' mixtures.

    Args:
        outputs: stacked, from :func:`predict_members` (``mu``: ``[E, B, M, F, 2]``).

    Returns:
        :class:`~cdstraj_jax.models.cdstraj.Outputs` of ``E · M`` modes, member-major
        (``mu``: ``[B, E·M, F, 2]``; ``mode_log_probs = log P_e(m) − log E``), the maneuver
        log-probabilities the log of the members' mean probabilities, and no neighbour parts.
    """

    def modes(x):  # [E, B, M, ...] -> [B, E·M, ...]
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape(x.shape[0], -1, *x.shape[3:])

    e = outputs.mu.shape[0]
    return model.Outputs(
        mode_log_probs=modes(outputs.mode_log_probs) - jnp.log(e),
        lat_log_probs=None if outputs.lat_log_probs is None else _log_mean(outputs.lat_log_probs),
        lon_log_probs=None if outputs.lon_log_probs is None else _log_mean(outputs.lon_log_probs),
        mu=modes(outputs.mu),
        sigma=modes(outputs.sigma),
        rho=modes(outputs.rho),
    )


def mean_point(outputs: model.Outputs, point_fn) -> np.ndarray:
    """``[B, F, 2]`` ``(1/E) Σ_e point_fn(member e)``, metres: the ensemble's point prediction.

    Args:
        outputs: stacked, from :func:`predict_members`.
        point_fn: one member's point prediction, e.g.
            :func:`cdstraj_jax.evaluation.evaluate.best_mode`.
    """
    e = outputs.mu.shape[0]
    points = [np.asarray(point_fn(member(outputs, i)), np.float64) for i in range(e)]
    return np.mean(points, axis=0).astype(np.float32)
