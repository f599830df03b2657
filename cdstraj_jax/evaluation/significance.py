"""Paired, vehicle-clustered bootstrap of the RMSE at each horizon: how sure a table cell is.

The windows of one vehicle overlap (a ``t0`` every 0.1 s on validation and test), so they are
not independent draws: the 4,584 US-101 test windows come from 133 vehicles (and the 36 with
a true position at 5 s from 36). Resampling windows would understate the spread. The bootstrap
here resamples whole vehicles (``(scene, agent_id)`` clusters) with replacement, and scores
two predictors on the same resample, so the spread of their difference is the paired one.

With clusters ``c``, per-horizon error sums ``S_ck = Σ_{i∈c} m_ik ‖ŷ_ik − y_ik‖²`` and counts
``n_ck = Σ_{i∈c} m_ik``, a resample that draws cluster ``c`` ``w_c`` times scores

    RMSE*(k) = sqrt( Σ_c w_c S_ck / Σ_c w_c n_ck ),

which at ``w = 1`` is exactly the table's RMSE (:mod:`cdstraj_jax.evaluation.metrics`). The
gain of A over B is ``1 − RMSE_A / RMSE_B`` (positive: A is better); its percentile interval
and the share of resamples with ``gain ≤ 0`` are reported per horizon.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import zipfile
from collections.abc import Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation.metrics import horizon_steps
from cdstraj_jax.io import atomic_path


@dataclasses.dataclass(frozen=True)
class PointErrors:
    """Per-window squared errors of one point predictor on one split.

    Attributes:
        sq: ``[windows, F]`` squared Euclidean error, m² (0 where ``mask`` is False).
        mask: ``[windows, F]`` whether the step has a true position.
        scene: ``[windows]`` scene names.
        agent_id: ``[windows]`` target agent ids (a cluster is ``(scene, agent_id)``).
        t0: ``[windows]`` prediction times, seconds (with scene and agent, a window's id).
    """

    sq: np.ndarray
    mask: np.ndarray
    scene: np.ndarray
    agent_id: np.ndarray
    t0: np.ndarray


def collect_errors(batches: Iterable[tuple[dict, np.ndarray]]) -> PointErrors:
    """Stacks ``(batch, pred)`` pairs into :class:`PointErrors`, dropping padded samples.

    Args:
        batches: each a batch of :meth:`SampleDataset.batches` and its ``[B, F, 2]`` point
            prediction, metres.
    """
    parts = []
    for batch, pred in batches:
        keep = np.asarray(batch["sample_mask"], bool)
        m = np.asarray(batch["fut_mask"], bool)[keep]
        d = np.asarray(pred, np.float64)[keep] - np.asarray(batch["fut"], np.float64)[keep]
        parts.append(
            (
                np.where(m, (d**2).sum(-1), 0.0),
                m,
                np.asarray(batch["scene"])[keep],
                np.asarray(batch["agent_id"])[keep],
                np.asarray(batch["t0"])[keep],
            )
        )
    if not parts:
        raise InputError(None, "no windows to score (empty split)")
    return PointErrors(*(np.concatenate(col) for col in zip(*parts, strict=True)))


ERROR_FIELDS = ("sq", "mask", "scene", "agent_id", "t0")


def save_errors(path: str | os.PathLike, errors: PointErrors, sample_hz: float) -> None:
    """Writes ``errors`` to the ``.npz`` file ``path``, atomically.

    Args:
        path: the destination; it holds the :class:`PointErrors` fields (``sq`` ``[windows,
            F]`` m², ``mask`` ``[windows, F]``, ``scene``, ``agent_id``, ``t0`` ``[windows]``)
            and ``sample_hz``.
        errors: one predictor's per-window errors.
        sample_hz: the windows' sample rate, Hz (it maps horizons to future steps).
    """
    arrays = {k: np.asarray(getattr(errors, k)) for k in ERROR_FIELDS}
    # scene names as fixed-width text, so that the file loads without pickle
    arrays["scene"] = arrays["scene"].astype(str)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        # through the open file: np.savez would append ".npz" to the temporary name
        np.savez(f, sample_hz=np.float64(sample_hz), **arrays)


def load_errors(path: str | os.PathLike) -> tuple[PointErrors, float]:
    """Reads a :func:`save_errors` file.

    Args:
        path: the ``.npz`` file.

    Returns:
        ``(errors, sample_hz)``: the :class:`PointErrors` and the sample rate, Hz.

    Raises:
        InputError: the file is not an ``.npz`` archive, lacks a field, or a field has the
            wrong shape or type (naming the file and the field).
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, TypeError, AttributeError, zipfile.BadZipFile) as e:
        # a lone .npy loads as an array, which is not a context manager (TypeError)
        raise InputError(path, f"not a per-window error file ({type(e).__name__}: {e})") from e
    for k in (*ERROR_FIELDS, "sample_hz"):
        if k not in arrays:
            raise InputError(path, f"field '{k}': missing")
    sq, mask, hz = arrays["sq"], arrays["mask"], arrays["sample_hz"]
    if sq.ndim != 2 or not np.issubdtype(sq.dtype, np.floating):
        raise InputError(path, f"field 'sq': {sq.dtype} of shape {sq.shape}, not [windows, F]")
    if mask.shape != sq.shape or mask.dtype != bool:
        raise InputError(path, f"field 'mask': {mask.dtype} {mask.shape}, not bool {sq.shape}")
    for k in ERROR_FIELDS[2:]:
        if arrays[k].shape != (len(sq),):
            raise InputError(
                path, f"field '{k}': shape {arrays[k].shape}, 'sq' has {len(sq)} windows"
            )
    if hz.shape != () or not np.issubdtype(hz.dtype, np.number) or not np.isfinite(hz) or hz <= 0:
        raise InputError(path, f"field 'sample_hz': {hz!r} is not a positive rate")
    return PointErrors(*(arrays[k] for k in ERROR_FIELDS)), float(hz)


def rmse_by_horizon(errors: PointErrors, sample_hz: float) -> dict[str, float | None]:
    """The table's RMSE at 1–5 s from per-window errors (the bootstrap at ``w = 1``).

    Args:
        errors: one predictor's per-window errors.
        sample_hz: the windows' sample rate, Hz.

    Returns:
        ``{"1s": RMSE, ...}`` in metres over every window; ``None`` where no window has a
        true position.
    """
    out = {}
    for name, k in horizon_steps(sample_hz, errors.sq.shape[1]).items():
        n = errors.mask[:, k].sum()
        out[name] = float(np.sqrt(errors.sq[:, k].sum() / n)) if n else None
    return out


def clusters(errors: PointErrors) -> np.ndarray:
    """``[windows]`` each window's vehicle, ``0 … C−1`` in sorted ``scene/agent_id`` order."""
    keys = np.char.add(np.char.add(errors.scene.astype(str), "/"), errors.agent_id.astype(str))
    return np.unique(keys, return_inverse=True)[1].reshape(-1)


def per_cluster(values: np.ndarray, cluster: np.ndarray) -> np.ndarray:
    """``[C, F]`` sums of ``values [windows, F]`` over each cluster's windows."""
    out = np.zeros((int(cluster.max()) + 1, values.shape[1]))
    np.add.at(out, cluster, values)
    return out


def cluster_sums(errors: PointErrors) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(cluster [windows], S [C, F], n [C, F])``: each window's cluster, per-cluster sums."""
    cluster = clusters(errors)
    return cluster, per_cluster(errors.sq, cluster), per_cluster(errors.mask, cluster)


@functools.cache
def make_paired_bootstrap(num_resamples: int) -> Callable:
    """Returns ``bootstrap(key, s_a, s_b, n) -> (rmse_a, rmse_b)``, each ``[R, F]``.

    ``s_a`` ``[A, C, F]`` and ``s_b`` ``[B, C, F]`` hold the per-cluster error sums of each
    side's runs (e.g. seeds), ``n`` ``[C, F]`` the counts; a side's RMSE is the mean of its
    runs' RMSEs, as a table's mean over seeds is. Written for one resample (draw ``C``
    clusters with replacement, weight the sums), then ``vmap``-ed over ``R = num_resamples``
    keys and jitted once per shape. Cached per ``R``, so repeated comparisons reuse one
    compiled function.

    Args:
        num_resamples: bootstrap resamples R.
    """

    def one(key, s_a, s_b, n):
        c = n.shape[0]
        w = jnp.bincount(jax.random.randint(key, (c,), 0, c), length=c).astype(n.dtype)
        den = w @ n
        rmse = lambda s: jnp.sqrt(jnp.einsum("c,scf->sf", w, s) / den).mean(0)  # noqa: E731
        return rmse(s_a), rmse(s_b)

    @jax.jit
    def bootstrap(key, s_a, s_b, n):
        keys = jax.random.split(key, num_resamples)
        return jax.vmap(one, in_axes=(0, None, None, None))(keys, s_a, s_b, n)

    return bootstrap


def _group(errors) -> list[PointErrors]:
    return [errors] if isinstance(errors, PointErrors) else list(errors)


def compare(
    errors_a: PointErrors | Sequence[PointErrors],
    errors_b: PointErrors | Sequence[PointErrors],
    key: jax.Array,
    *,
    sample_hz: float,
    num_resamples: int = 2000,
    level: float = 0.95,
) -> dict:
    """RMSE of A and B at 1–5 s with vehicle-clustered bootstrap intervals, and A's gain.

    Each side is one predictor or several (e.g. a model's seeds); a side's RMSE is then the
    mean of its predictors' RMSEs, in the point estimate and in every resample, so the
    interval is that of a table's mean over seeds against the same vehicles.

    Args:
        errors_a, errors_b: each predictor on the same windows, in the same order.
        key: the bootstrap's key.
        sample_hz: the windows' sample rate (horizon ``k s`` is future index ``k·hz − 1``).
        num_resamples: bootstrap resamples.
        level: the central interval's coverage.

    Returns:
        ``{"horizons": {"1s": {...}, ...}, "windows", "clusters", "resamples", "level"}``; a
        horizon holds ``rmse_a_m``, ``rmse_b_m`` (the point estimates), ``rmse_a_ci_m``,
        ``rmse_b_ci_m``, ``gain`` (``1 − RMSE_A/RMSE_B``), ``gain_ci``, ``p_gain_le_0`` (the
        share of resamples in which A is not better), ``windows`` and ``clusters`` with a true
        position there, and ``resamples_scored`` (those that drew one of those clusters). The
        gain's entries are ``None`` where B is exact (RMSE 0).

    Raises:
        InputError: the predictors do not hold the same windows, or a side is empty.
    """
    group_a, group_b = _group(errors_a), _group(errors_b)
    if not group_a or not group_b:
        raise InputError(None, "each side of a comparison needs at least one predictor")
    ref = group_a[0]
    for e in group_a[1:] + group_b:
        same = (
            e.sq.shape == ref.sq.shape
            and np.array_equal(e.mask, ref.mask)
            and np.array_equal(e.scene, ref.scene)
            and np.array_equal(e.agent_id, ref.agent_id)
            and np.array_equal(e.t0, ref.t0)
        )
        if not same:
            raise InputError(None, "the predictors were not scored on the same windows")
    if not 0.0 < level < 1.0:
        raise InputError(None, f"level: {level} is not in (0, 1)")
    if num_resamples < 1:
        raise InputError(None, f"resamples: {num_resamples} is not a positive count")
    # Every predictor holds the same windows (checked above), so one clustering serves all.
    cluster, _, n = cluster_sums(ref)
    s_a = np.stack([per_cluster(e.sq, cluster) for e in group_a])
    s_b = np.stack([per_cluster(e.sq, cluster) for e in group_b])
    boot = make_paired_bootstrap(num_resamples)
    ra, rb = (np.asarray(r, np.float64) for r in boot(key, s_a, s_b, n))
    lo, hi = (1.0 - level) / 2.0, 1.0 - (1.0 - level) / 2.0

    def ci(v):
        return [float(np.quantile(v, lo)), float(np.quantile(v, hi))] if len(v) else None

    out = {}
    for name, k in horizon_steps(sample_hz, ref.sq.shape[1]).items():
        if n[:, k].sum() == 0:
            out[name] = None
            continue
        a = float(np.sqrt(s_a[:, :, k].sum(1) / n[:, k].sum()).mean())
        b = float(np.sqrt(s_b[:, :, k].sum(1) / n[:, k].sum()).mean())
        # A resample that drew no vehicle with a true position here scores nothing (NaN), and
        # the gain is undefined where B is exact; both are left out of the intervals.
        drew = np.isfinite(ra[:, k])
        has_gain = drew & (rb[:, k] > 0)
        gain = 1.0 - ra[has_gain, k] / rb[has_gain, k]
        out[name] = {
            "rmse_a_m": a,
            "rmse_b_m": b,
            "rmse_a_ci_m": ci(ra[drew, k]),
            "rmse_b_ci_m": ci(rb[drew, k]),
            "gain": 1.0 - a / b if b > 0 else None,
            "gain_ci": ci(gain),
            "p_gain_le_0": float(np.mean(gain <= 0.0)) if len(gain) else None,
            "windows": int(n[:, k].sum()),
            "clusters": int((n[:, k] > 0).sum()),
            "resamples_scored": int(drew.sum()),
        }
    return {
        "horizons": out,
        "windows": int(len(cluster)),
        "clusters": int(cluster.max()) + 1,
        "resamples": num_resamples,
        "level": level,
    }


def format_comparison(result: dict) -> str:
    """The text ``cdstraj compare`` prints: one row per horizon."""
    pct = int(round(100 * result["level"]))
    side = lambda x: x[0] if len(x) == 1 else f"mean of {len(x)}: {', '.join(x)}"  # noqa: E731
    ens = result.get("ensemble")
    lines = [
        f"A: ensemble of {len(result['a'])}: {', '.join(result['a'])}"
        if ens
        else f"A: {side(result['a'])}",
        f"B: {side(result['b'])}",
        f"{result['split']} split: {result['windows']} windows of {result['clusters']} vehicles; "
        f"{result['resamples']} resamples of vehicles, {pct} % intervals",
        f"{'':4} {'windows':>8} {'vehicles':>8}  {'RMSE A (m)':>20}  {'RMSE B (m)':>20}  "
        f"{'gain of A over B':>24}  {'P(gain<=0)':>10}",
    ]
    for name, h in result["horizons"].items():
        if h is None:
            lines.append(f"{name:4} {0:8d} {0:8d}  (no true positions)")
            continue
        a, b, g = h["rmse_a_ci_m"], h["rmse_b_ci_m"], h["gain_ci"]
        if h["gain"] is None or g is None:
            gain = f"{'(B is exact)':>24}  {'':>10}"
        else:
            gain = (
                f"{100 * h['gain']:+7.1f} % [{100 * g[0]:+6.1f}, {100 * g[1]:+6.1f}]  "
                f"{h['p_gain_le_0']:10.3f}"
            )
        lines.append(
            f"{name:4} {h['windows']:8d} {h['clusters']:8d}  "
            f"{h['rmse_a_m']:6.2f} [{a[0]:5.2f}, {a[1]:5.2f}]  "
            f"{h['rmse_b_m']:6.2f} [{b[0]:5.2f}, {b[1]:5.2f}]  " + gain
        )
    return "\n".join(lines)
