"""``cdstraj predict``: a run's predictions for a split, to Parquet, in both frames.

One row per sample: ``scene, agent_id, t0, origin_x, origin_y, rotation`` (to map back),
``mode_probs [M]`` (``M = 6`` maneuver modes, lateral-major: keep/normal, keep/braking,
left/normal, ...), ``mu [M, F, 2]`` and ``sigma [M, F, 2]`` (metres, agent frame), ``rho
[M, F]``, ``mu_scene [M, F, 2]`` (metres, the scene's frame), ``best_mode``, and
``lat_probs [3]``, ``lon_probs [2]`` where the model has maneuver heads. Array columns are
fixed-size lists of the flattened arrays; their shapes are in the schema metadata. With
``--target-samples K``: ``target_samples [K, F, 2]`` (agent frame) and ``target_samples_scene``,
K futures of the target drawn from its maneuver mixture (a mode by its probability, then each
frame's Gaussian), beside the K diffusion units of each neighbour that ``--units`` sets.

An ensemble of runs (``cdstraj predict --ensemble RUN RUN...``) writes its pooled mixture
(:func:`cdstraj_jax.evaluation.ensemble.pool`): ``E · M`` modes, member-major (mode ``j`` is
member ``j // M``'s mode ``j % M``, at probability ``P_e(m) / E``), ``best_mode`` the pooled
mixture's most probable component, the maneuver probabilities the members' mean, and two more
columns, ``point [F, 2]`` and ``point_scene [F, 2]``: the mean of the members' most probable
modes, the point ``cdstraj evaluate --ensemble`` scores. Its metadata names the members
(``ensemble``, a JSON list) and ``checkpoint_step`` is their steps, a JSON list.

``cdstraj inspect preds.parquet`` summarises such a file (:func:`summarize_predictions`).
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cdstraj_jax.data.sample_dataset import SampleDataset
from cdstraj_jax.data.windows import to_scene
from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation import ensemble as ens
from cdstraj_jax.evaluation.evaluate import load_predictor, point_fn, predicted_batches
from cdstraj_jax.io import atomic_path, check_output_file
from cdstraj_jax.models.mixture import sample_trajectories

TABLE = "predictions"
"""The ``cdstraj.table`` schema metadata of a predictions file."""


def is_predictions(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a Parquet file written by :func:`predict_run` (by its metadata)."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException):  # not Parquet: another reader names the problem
        return False
    return meta.get(b"cdstraj.table") == TABLE.encode()


def summarize_predictions(path: str | os.PathLike) -> dict:
    """What ``cdstraj inspect`` prints for a predictions file: rows, split, modes, the
    checkpoint step(s), the ensemble's members where there are some, and each column's
    per-row shape."""
    pf = pq.ParquetFile(path)
    meta = {k.decode(): v.decode() for k, v in (pf.schema_arrow.metadata or {}).items()}
    shapes = json.loads(meta.get("shapes", "{}"))
    scenes = pq.read_table(path, columns=["scene"]).column("scene")
    out = {
        "path": str(path),
        "table": TABLE,
        "rows": pf.metadata.num_rows,
        "split": meta.get("split"),
        "scenes": len(pc.unique(scenes)),
        "modes": shapes.get("mode_probs", [None])[0],
        "checkpoint_step": json.loads(meta.get("checkpoint_step", "null")),
    }
    if "ensemble" in meta:
        out["ensemble"] = json.loads(meta["ensemble"])
    out["columns"] = {name: shapes.get(name, []) for name in pf.schema_arrow.names}
    return out


def _in_scene(a: np.ndarray, origin) -> np.ndarray:
    """``[n, ..., 2]`` agent-frame points, metres, in the scene's frame; ``origin`` is the rows'
    ``(origin_x, origin_y, rotation)``."""
    return to_scene(a.reshape(len(a), -1, 2), *origin).reshape(a.shape)


def _fsl(a: np.ndarray) -> pa.Array:
    n = a.shape[0]
    flat = np.ascontiguousarray(a, dtype=np.float32).reshape(n, -1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat.shape[1])


def predict_run(
    workdir,
    data_dir,
    out: str | os.PathLike,
    *,
    split: str = "test",
    which: str = "best",
    seed: int = 0,
    batch_size: int | None = None,
    schedule=None,
    sampler=None,
    num_units: int | None = None,
    overwrite: bool = False,
    target_samples: int = 0,
) -> dict:
    """Writes ``out`` (Parquet, atomically); returns ``{"rows", "out", "modes"}``.

    Args:
        workdir: a training run's workdir, or a sequence of them, predicted as one ensemble
            (module docstring).
        seed: batch ``i`` is predicted with ``fold_in(key(seed), i)``, as ``cdstraj evaluate``
            predicts it, so the rows are the predictions it scores.
        schedule, sampler, num_units: how the neighbours' units are sampled
            (:func:`~cdstraj_jax.evaluation.evaluate.sampling`; ``None``: the run's own).
        overwrite: replace an existing ``out`` (else it is refused before any work).
        target_samples: ``K`` futures of each target drawn from its predicted mixture
            (:func:`~cdstraj_jax.models.mixture.sample_trajectories`), written as
            ``target_samples`` ``[K, F, 2]`` (agent frame) and ``target_samples_scene``; 0
            writes none. They draw from their own stream, ``fold_in(key(seed), 2**32 - 1)``,
            so the modes are the same with and without them.
    """
    if target_samples < 0:
        raise InputError(None, f"--target-samples {target_samples}: need 0 or more")
    check_output_file(out, overwrite=overwrite)
    ds = SampleDataset(data_dir)
    cfg, params, step = load_predictor(workdir, which=which, data=ds)
    ensemble = isinstance(params, ens.Ensemble)
    sample_key = jax.random.fold_in(jax.random.key(seed), np.uint32(2**32 - 1))
    parts: dict[str, list] = {}
    for i, (batch, out_b) in enumerate(
        predicted_batches(
            params,
            ds,
            cfg,
            split,
            jax.random.key(seed),
            schedule=schedule,
            sampler=sampler,
            num_units=num_units,
            batch_size=batch_size,
        )
    ):
        keep = np.asarray(batch["sample_mask"])
        point = None
        if ensemble:
            point = point_fn(params, "mode")(out_b)[keep]  # what evaluate --ensemble scores
            out_b = ens.pool(out_b)
        mu = np.asarray(out_b.mu)[keep]
        origin = (batch["origin_x"][keep], batch["origin_y"][keep], batch["rotation"][keep])
        cols = {
            "scene": batch["scene"][keep],
            "agent_id": batch["agent_id"][keep],
            "t0": batch["t0"][keep],
            "origin_x": batch["origin_x"][keep],
            "origin_y": batch["origin_y"][keep],
            "rotation": batch["rotation"][keep],
            "mode_probs": np.asarray(out_b.mode_probs)[keep],
            "best_mode": np.argmax(np.asarray(out_b.mode_log_probs)[keep], -1),
            "mu": mu,
            "sigma": np.asarray(out_b.sigma)[keep],
            "rho": np.asarray(out_b.rho)[keep],
            "mu_scene": _in_scene(mu, origin),
        }
        if out_b.lat_log_probs is not None:
            cols["lat_probs"] = np.asarray(out_b.lat_probs)[keep]
            cols["lon_probs"] = np.asarray(out_b.lon_probs)[keep]
        if target_samples:
            futures, _ = sample_trajectories(
                out_b, jax.random.fold_in(sample_key, i), target_samples
            )
            futures = np.asarray(futures)[keep]
            cols["target_samples"] = futures
            cols["target_samples_scene"] = _in_scene(futures, origin)
        if point is not None:
            cols["point"] = point
            cols["point_scene"] = _in_scene(point, origin)
        for k, v in cols.items():
            parts.setdefault(k, []).append(v)
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    shapes = {k: list(v.shape[1:]) for k, v in arrays.items() if v.ndim > 1}
    table = pa.table(
        {k: (_fsl(v) if v.ndim > 1 else pa.array(v)) for k, v in arrays.items()}
    ).replace_schema_metadata(
        {
            "cdstraj.table": TABLE,
            "shapes": json.dumps(shapes),
            "checkpoint_step": json.dumps(step),
            "split": split,
            **({"ensemble": json.dumps([str(r) for r in params.runs])} if ensemble else {}),
        }
    )
    with atomic_path(out) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return {"rows": table.num_rows, "out": str(out), "modes": int(arrays["mu"].shape[1])}
