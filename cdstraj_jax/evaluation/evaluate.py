"""Evaluation of a trained model or a physics baseline on a split of a sample directory.

The prediction that RMSE, ADE and FDE score is, by default (``point="mode"``), the mean of the
most probable maneuver's mode (``argmax_m P(lat) P(lon)``), as in the CS-LSTM / STDAN tables.
``point="mean"`` scores the mixture mean ``Σ_m P(m) μ_m`` instead: the point that minimises the
expected squared error under the predicted distribution, so the RMSE-optimal choice when the
maneuver is uncertain (it is not the paper's protocol; tables say which one they use). NLL is
the per-step mixture over all modes (:mod:`cdstraj_jax.evaluation.metrics`) either way.

Wherever a run's workdir is taken, a sequence of workdirs is an ensemble of those runs
(:mod:`cdstraj_jax.evaluation.ensemble`): the mean of the members' points, the NLL of their
pooled mixture.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cdstraj_jax.config import Config, from_dict
from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation import ensemble as ens
from cdstraj_jax.evaluation.baselines import BASELINES, baseline_predict
from cdstraj_jax.evaluation.metrics import MetricAccumulator
from cdstraj_jax.models import cdstraj as model
from cdstraj_jax.training.losses import bivariate_nll
from cdstraj_jax.training.runs import load_run as load_run  # a run is loaded there


@jax.jit
def point_nll(outputs: model.Outputs, fut: jax.Array) -> jax.Array:
    """``[B, F]`` ``−log Σ_m P(m) N₂(y_f | μ_mf, Σ_mf)``, nats, positions in metres."""
    lp = -bivariate_nll(outputs.mu, outputs.sigma, outputs.rho, fut[:, None])  # [B, M, F]
    return -jax.nn.logsumexp(outputs.mode_log_probs[..., None] + lp, axis=1)


def best_mode(outputs: model.Outputs) -> np.ndarray:
    """``[B, F, 2]`` the mean of the most probable mode."""
    m = np.asarray(jnp.argmax(outputs.mode_log_probs, axis=-1))
    return np.asarray(outputs.mu)[np.arange(len(m)), m]


def mixture_mean(outputs: model.Outputs) -> np.ndarray:
    """``[B, F, 2]`` ``Σ_m P(m) μ_m``, the mean of the predicted mixture (metres)."""
    w = np.exp(np.asarray(outputs.mode_log_probs, np.float64))  # [B, M]
    w = w / w.sum(-1, keepdims=True)
    return np.einsum("bm,bmfd->bfd", w, np.asarray(outputs.mu, np.float64)).astype(np.float32)


POINTS = {"mode": best_mode, "mean": mixture_mean}
"""The point predictions RMSE/ADE/FDE can score (``point=``)."""


def sampling(cfg: Config, schedule=None, sampler=None, num_units: int | None = None) -> tuple:
    """``(schedule, sampler, num_units)`` with each ``None`` replaced by the run's own: its
    config's schedule (:func:`~cdstraj_jax.models.cdstraj.default_schedule`), sampler
    (:func:`~cdstraj_jax.models.cdstraj.default_sampler`) and ``diffusion.num_units``.

    Raises:
        InputError: a sampler with more steps than the run's ``Γ``, or a schedule of
            another ``Γ``, or ``num_units < 1``.
    """
    num_steps = cfg.diffusion.num_steps
    schedule = model.default_schedule(cfg) if schedule is None else schedule
    sampler = model.default_sampler(cfg) if sampler is None else sampler
    num_units = cfg.diffusion.num_units if num_units is None else num_units
    if schedule.num_steps != num_steps:
        raise InputError(
            None,
            f"the schedule has {schedule.num_steps} steps; the run was trained with {num_steps}",
        )
    try:
        sampler.timesteps(num_steps)
    except ValueError as e:
        raise InputError(None, f"--inference-steps: {e}") from None
    if isinstance(num_units, bool) or not isinstance(num_units, int | np.integer) or num_units < 1:
        raise InputError(None, f"--units must be a positive integer, got {num_units!r}")
    return schedule, sampler, int(num_units)


def point_fn(params, point: str):
    """The function from :func:`predicted_batches`' outputs to the ``[B, F, 2]`` point that
    ``point`` (a key of :data:`POINTS`) scores: one model's, or for an
    :class:`~cdstraj_jax.evaluation.ensemble.Ensemble` the mean of its members'."""
    if isinstance(params, ens.Ensemble):
        return functools.partial(ens.mean_point, point_fn=POINTS[point])
    return POINTS[point]


def predicted_batches(
    params,
    ds: SampleDataset,
    cfg: Config,
    split: str,
    key: jax.Array,
    *,
    schedule=None,
    sampler=None,
    num_units: int | None = None,
    batch_size: int | None = None,
    max_batches: int | None = None,
    progress: bool = False,
) -> Iterator[tuple[dict, model.Outputs]]:
    """Yields ``(batch, outputs)`` over ``split`` in file order (padded batches); with
    ``progress``, a progress bar of the batches on stderr.

    Batch ``i`` is predicted with ``fold_in(key, i)``, so the same key gives the same
    predictions in :func:`evaluate_points` and :func:`predictor_errors`. For an
    :class:`~cdstraj_jax.evaluation.ensemble.Ensemble` the outputs are the members', stacked
    (:func:`~cdstraj_jax.evaluation.ensemble.predict_members`).
    """
    schedule, sampler, num_units = sampling(cfg, schedule, sampler, num_units)
    bs = batch_size or cfg.train.eval_batch_size
    predict = ens.predict_members if isinstance(params, ens.Ensemble) else model.predict
    batches = ds.batches(split, bs, shuffle=False, pad=True)
    if progress:
        from tqdm import tqdm

        total = ds.num_batches(split, bs)
        batches = tqdm(batches, total=total, desc=f"evaluate {split}", unit="batch")
    for i, batch in enumerate(batches):
        if max_batches is not None and i >= max_batches:
            break
        out = predict(
            params,
            batch,
            jax.random.fold_in(key, i),
            schedule=schedule,
            sampler=sampler,
            num_units=num_units,
            # an ensemble reports no neighbour metrics (module docstring), so keeps no units
            return_units=predict is model.predict,
        )
        yield batch, out


def evaluate_points(
    params,
    ds: SampleDataset,
    cfg: Config,
    split: str,
    key: jax.Array,
    points: tuple[str, ...] = ("mode",),
    *,
    schedule=None,
    sampler=None,
    num_units: int | None = None,
    batch_size: int | None = None,
    max_batches: int | None = None,
    nested: bool = False,
    progress: bool = False,
) -> dict[str, dict]:
    """Metrics of the model on ``split``, once per point prediction, from one prediction pass.

    The diffusion sampling and the decoder run once per batch; only the point that RMSE, ADE
    and FDE score differs between the results, so NLL, maneuver accuracies and the neighbour
    minADE/minFDE are the same in each.

    Args:
        params: a run's parameters, or an :class:`~cdstraj_jax.evaluation.ensemble.Ensemble`
            (scored by its mean point and pooled mixture; no neighbour metrics).
        key: split per batch by ``fold_in``; the same key gives the same metrics.
        points: the point predictions to score, keys of :data:`POINTS`.
        schedule, sampler, num_units: how the diffusion samples (:func:`sampling`; ``None``:
            the run's own).
        nested: the full nested results (:meth:`MetricAccumulator.result`); otherwise flat
            dicts for logging (``rmse_1s_m`` … ``rmse_5s_m``, ``rmse_mean_m``, ``nll``, ...).

    Returns:
        ``{point: result}`` for each of ``points``.

    Raises:
        InputError: an unknown point, or none.
    """
    unknown = [p for p in points if p not in POINTS]
    if unknown or not points:
        raise InputError(
            None,
            f"--point {unknown[0] if unknown else '(none)'}: unknown (known: {', '.join(POINTS)})",
        )
    accs = {p: MetricAccumulator(cfg.data.fut_len, cfg.data.sample_hz) for p in points}
    point_fns = {p: point_fn(params, p) for p in points}
    for batch, out in predicted_batches(
        params,
        ds,
        cfg,
        split,
        key,
        schedule=schedule,
        sampler=sampler,
        num_units=num_units,
        batch_size=batch_size,
        max_batches=max_batches,
        progress=progress,
    ):
        preds = {p: fn(out) for p, fn in point_fns.items()}
        if isinstance(params, ens.Ensemble):
            out = ens.pool(out)  # the distribution NLL and the maneuvers are scored on
        nll = np.asarray(point_nll(out, jnp.asarray(batch["fut"])))
        lat_pred = lon_pred = lat_probs = lon_probs = None
        if out.lat_log_probs is not None:
            lat_pred = np.asarray(jnp.argmax(out.lat_log_probs, -1))
            lon_pred = np.asarray(jnp.argmax(out.lon_log_probs, -1))
            lat_probs = np.exp(np.asarray(out.lat_log_probs, np.float64))
            lon_probs = np.exp(np.asarray(out.lon_log_probs, np.float64))
        units = mask = None
        if out.nbr_units is not None:
            units = np.asarray(out.nbr_units)
            mask = np.asarray(batch["nbr_fut_mask"]) & np.asarray(out.nbr_pred_mask)[..., None]
        for p, acc in accs.items():
            acc.add(
                pred=preds[p],
                fut=batch["fut"],
                fut_mask=batch["fut_mask"],
                sample_mask=batch["sample_mask"],
                lat=batch["lat_maneuver"],
                lon=batch["lon_maneuver"],
                nll=nll,
                lat_pred=lat_pred,
                lon_pred=lon_pred,
                lat_probs=lat_probs,
                lon_probs=lon_probs,
            )
            if units is not None:
                acc.add_neighbours(
                    samples=units,
                    nbr_fut=batch["nbr_fut"],
                    nbr_fut_mask=mask,
                    sample_mask=batch["sample_mask"],
                )
    results = {p: acc.result() for p, acc in accs.items()}
    return results if nested else {p: flatten(r) for p, r in results.items()}


def evaluate_params(
    params,
    ds: SampleDataset,
    cfg: Config,
    split: str,
    key: jax.Array,
    *,
    point: str = "mode",
    **kwargs,
) -> dict:
    """Metrics of the model on ``split`` at one point prediction (:func:`evaluate_points`).

    Args:
        point: the point prediction scored by RMSE/ADE/FDE, a key of :data:`POINTS`.
        **kwargs: ``schedule``, ``sampler``, ``num_units``, ``batch_size``,
            ``max_batches`` and ``nested``, as :func:`evaluate_points` takes them.

    Raises:
        InputError: an unknown ``point``.
    """
    return evaluate_points(params, ds, cfg, split, key, (point,), **kwargs)[point]


def baseline_batches(
    name: str, ds: SampleDataset, cfg: Config, split: str, *, batch_size: int = 1024
) -> Iterator[tuple[dict, np.ndarray]]:
    """Yields ``(batch, pred [B, F, 2])`` of the ``cv`` / ``ca`` baseline over ``split``."""
    if name not in BASELINES:
        raise InputError(None, f"--baseline {name}: unknown (known: {', '.join(BASELINES)})")
    dt = 1.0 / cfg.data.sample_hz
    for batch in ds.batches(split, batch_size, shuffle=False, pad=False):
        yield batch, baseline_predict(name, batch["hist"], cfg.data.fut_len, dt)


def evaluate_baseline(
    name: str, ds: SampleDataset, cfg: Config, split: str, *, batch_size: int = 1024
) -> dict:
    """Nested metrics of the ``cv`` / ``ca`` baseline on ``split`` (no NLL)."""
    acc = MetricAccumulator(cfg.data.fut_len, cfg.data.sample_hz)
    for batch, pred in baseline_batches(name, ds, cfg, split, batch_size=batch_size):
        acc.add(
            pred=pred,
            fut=batch["fut"],
            fut_mask=batch["fut_mask"],
            sample_mask=batch["sample_mask"],
            lat=batch["lat_maneuver"],
            lon=batch["lon_maneuver"],
        )
    return acc.result()


def flatten(result: dict) -> dict:
    """The scalar metrics of a nested result, flat, for logs and best-checkpoint selection."""
    out = {f"rmse_{k}_m": v for k, v in result["rmse_m"].items()}
    vals = [v for v in result["rmse_m"].values() if v is not None]
    out["rmse_mean_m"] = float(np.mean(vals)) if vals else None
    for k in (
        "nll",
        "ade_m",
        "fde_m",
        "nbr_min_ade_m",
        "nbr_min_fde_m",
        "lat_accuracy",
        "lon_accuracy",
        "lat_majority_share",
        "lon_majority_share",
        "lat_ece",
        "lon_ece",
    ):
        if result.get(k) is not None:
            out[k] = result[k]
    return out


def load_predictor(
    workdir: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    which: str = "best",
    data: SampleDataset | None = None,
):
    """``(cfg, params, step)`` of a run (:func:`load_run`), or of an ensemble of runs when
    ``workdir`` is a sequence: then ``params`` is an
    :class:`~cdstraj_jax.evaluation.ensemble.Ensemble`, ``cfg`` the first member's and ``step``
    the members' steps, as a list.

    Raises:
        InputError: a workdir that is not a run, incompatible data, or members of different
            architectures (:func:`~cdstraj_jax.evaluation.ensemble.stack`).
    """
    if isinstance(workdir, str | os.PathLike):
        return load_run(workdir, which=which, data=data)
    loaded = [load_run(w, which=which, data=data) for w in workdir]
    stacked = ens.stack([params for _, params, _ in loaded], workdir)
    return loaded[0][0], stacked, [step for _, _, step in loaded]


def evaluate_run(
    workdir: str | os.PathLike | Sequence[str | os.PathLike],
    data_dir: str | os.PathLike,
    split: str = "test",
    *,
    which: str = "best",
    baseline: str | None = None,
    schedule=None,
    sampler=None,
    num_units: int | None = None,
    seed: int = 0,
    point: str = "mode",
    points: tuple[str, ...] | None = None,
    progress: bool = False,
) -> dict:
    """What ``cdstraj evaluate`` prints: metrics of a run (or a baseline) on ``split``.

    ``point`` picks the model's point prediction (:data:`POINTS`); baselines have one. With
    ``points``, the run is scored at each of them from one prediction pass
    (:func:`evaluate_points`) and the result is ``{point: metrics}``. A sequence of workdirs
    is scored as one ensemble (:func:`load_predictor`); its result names the members
    (``ensemble``) and their checkpoint steps.
    """
    ds = SampleDataset(data_dir)
    if baseline is not None:
        cfg = Config()
        if workdir is not None and (Path(workdir) / "config.json").exists():
            cfg = from_dict(json.loads((Path(workdir) / "config.json").read_text()))
        ds.check_compatible(cfg.data)
        result = evaluate_baseline(baseline, ds, cfg, split)
        return {**result, "model": baseline, "split": split}
    cfg, params, step = load_predictor(workdir, which=which, data=ds)
    members = {"ensemble": list(params.runs)} if isinstance(params, ens.Ensemble) else {}
    results = evaluate_points(
        params,
        ds,
        cfg,
        split,
        jax.random.key(seed),
        (point,) if points is None else tuple(points),
        nested=True,
        schedule=schedule,
        sampler=sampler,
        num_units=num_units,
        progress=progress,
    )
    results = {
        p: {
            **r,
            "model": cfg.name,
            "point": p,
            "checkpoint": {"which": which, "step": step},
            "split": split,
            **members,
        }
        for p, r in results.items()
    }
    return results[point] if points is None else results


def predictor_errors(
    predictor: str | Sequence[str],
    ds: SampleDataset,
    split: str,
    *,
    which: str = "best",
    seed: int = 0,
    point: str = "mode",
    schedule=None,
    sampler=None,
    num_units: int | None = None,
):
    """Per-window errors (:class:`~cdstraj_jax.evaluation.significance.PointErrors`) of a
    predictor: a physics baseline's name (``cv``, ``ca``), a training run's workdir, or a
    sequence of workdirs, scored as one ensemble (:func:`load_predictor`).

    A run is predicted as :func:`evaluate_run` predicts it (key ``jax.random.key(seed)``,
    folded per batch), so its RMSE is the one ``cdstraj evaluate`` prints with that seed.

    Raises:
        InputError: not a baseline nor a workdir, an unknown point, or incompatible data.
    """
    from cdstraj_jax.evaluation.significance import collect_errors

    single = isinstance(predictor, str | os.PathLike)
    if single and predictor in BASELINES:
        return collect_errors(baseline_batches(predictor, ds, Config(data=ds.data_config), split))
    if point not in POINTS:
        raise InputError(None, f"--point {point}: unknown (known: {', '.join(POINTS)})")
    for run in [predictor] if single else predictor:
        if not (Path(run) / "config.json").exists():
            raise InputError(
                run,
                f"neither a baseline ({', '.join(BASELINES)}) nor a training workdir "
                "(no config.json)",
            )
    cfg, params, _ = load_predictor(predictor, which=which, data=ds)
    batches = predicted_batches(
        params,
        ds,
        cfg,
        split,
        jax.random.key(seed),
        schedule=schedule,
        sampler=sampler,
        num_units=num_units,
    )
    fn = point_fn(params, point)
    return collect_errors((b, fn(out)) for b, out in batches)


def compare_predictors(
    a: str | list[str],
    b: str | list[str],
    data_dir: str | os.PathLike,
    split: str = "test",
    *,
    resamples: int = 2000,
    bootstrap_seed: int = 0,
    level: float = 0.95,
    ensemble: bool = False,
    **predict_kwargs,
) -> dict:
    """What ``cdstraj compare`` prints: A against B on the same windows, with vehicle-clustered
    bootstrap intervals (:func:`cdstraj_jax.evaluation.significance.compare`).

    Args:
        a, b: each a baseline's name (``cv``, ``ca``) or a training run's workdir, or a list
            of them (e.g. a model's seeds), whose RMSEs are averaged.
        resamples, bootstrap_seed, level: the bootstrap's resamples, seed and coverage.
        ensemble: ``a``'s runs are one ensemble (:func:`load_predictor`), not a group
            whose RMSEs are averaged.
        **predict_kwargs: ``which``, ``seed``, ``point``, ``schedule``, ``sampler`` and
            ``num_units`` of :func:`predictor_errors`, for the runs.
    """
    from cdstraj_jax.evaluation.significance import compare

    a, b = ([str(x)] if isinstance(x, str | os.PathLike) else [str(y) for y in x] for x in (a, b))
    ds = SampleDataset(data_dir)
    # Runs share the sampling seed on purpose (common random numbers, as separate
    # ``cdstraj evaluate --seed`` calls would): the comparison is of the models, not the draws.
    if ensemble:
        if len(a) < 2 or any(x in BASELINES for x in a):
            raise InputError(None, f"--ensemble needs two training runs or more, got {a}")
        errors = [[predictor_errors(a, ds, split, **predict_kwargs)]]
    else:
        errors = [[predictor_errors(x, ds, split, **predict_kwargs) for x in a]]
    errors.append([predictor_errors(x, ds, split, **predict_kwargs) for x in b])
    result = compare(
        *errors,
        jax.random.key(bootstrap_seed),
        sample_hz=ds.data_config.sample_hz,
        num_resamples=resamples,
        level=level,
    )
    return {"a": a, "b": b, "split": split, "ensemble": ensemble, **result}
