"""Pictures a person wants to see: a predicted scene, and the training curves (extra ``plot``).

Everything is drawn in the target's agent frame (metres; x forward along the target's heading at
``t0``, y to its left), so every scene reads the same way: the target drives to the right.
"""

from __future__ import annotations

import itertools
import json
import os

import numpy as np

from cdstraj_jax.config import TrainConfig
from cdstraj_jax.data.windows import LAT_CLASSES, LON_CLASSES
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_path


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError(None, "plots need matplotlib: pip install 'cdstraj-jax[plot]'") from None
    return plt


def mode_names(num_modes: int | None = None) -> list[str]:
    """Names of the 6 maneuver modes in the decoder's order (lateral-major); for another
    ``num_modes`` (a model without the maneuver decoder), ``mode 0``, ``mode 1``, ..."""
    names = [f"{lat}/{lon}" for lat in LAT_CLASSES for lon in LON_CLASSES]
    if num_modes is None or num_modes == len(names):
        return names
    return [f"mode {m}" for m in range(num_modes)]


def _ellipse(ax, mu, sx, sy, rho, color, alpha):
    from matplotlib.patches import Ellipse

    cov = np.array([[sx**2, rho * sx * sy], [rho * sx * sy, sy**2]])
    vals, vecs = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * np.sqrt(np.maximum(vals[::-1], 0))
    ax.add_patch(Ellipse(mu, w, h, angle=angle, fill=False, color=color, alpha=alpha, lw=1))


def plot_scene(
    path: str | os.PathLike,
    sample: dict,
    *,
    modes=None,
    mode_probs=None,
    sigma=None,
    rho=None,
    nbr_samples=None,
    nbr_pred=None,
    top_modes: int = 3,
    sample_hz: float = 5.0,
    title: str | None = None,
    names: list[str] | None = None,
    legend_modes: int | None = None,
    point=None,
    lanes=None,
) -> None:
    """Draws one sample with its predictions to a PNG.

    Args:
        path: the PNG to write (atomically).
        sample: one sample's arrays: ``hist [H, 2]``, ``fut [F, 2]``, ``fut_mask [F]``,
            ``nbr_hist [N, H, 2]``, ``nbr_hist_mask [N, H]``, ``nbr_fut [N, F, 2]``,
            ``nbr_fut_mask [N, F]`` (metres, agent frame); optional ``scene``, ``agent_id``,
            ``t0`` for the title.
        modes: ``[M, F, 2]`` predicted mode means; mode_probs ``[M]``.
        sigma: ``[M, F, 2]`` standard deviations, metres; rho ``[M, F]`` correlations — the
            1σ ellipses are drawn at every whole second for the ``top_modes`` most probable.
        nbr_samples: ``[N, K, F, 2]`` the diffusion branch's K samples of each neighbour's future.
        nbr_pred: ``[N, F, 2]`` Ω's neighbour futures.
        names: the modes' legend names (default: the 6 maneuvers, else ``mode m``).
        legend_modes: name only this many of the most probable modes in the legend (an
            ensemble's pooled mixture has ``E · 6``); the rest are drawn unnamed.
        point: ``[F, 2]`` a point prediction that is not one of the modes (an ensemble's
            mean point), drawn dotted.
        lanes: ``[P, 2]`` lane-line polylines in the agent frame
            (:func:`~cdstraj_jax.data.lane_lines.lane_lines`), drawn thin and dash-dotted.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(13, 4.2), dpi=110)
    hist, fut, fmask = sample["hist"], sample["fut"], np.asarray(sample["fut_mask"], bool)
    nh, nhm = sample["nbr_hist"], np.asarray(sample["nbr_hist_mask"], bool)
    nf, nfm = sample["nbr_fut"], np.asarray(sample["nbr_fut_mask"], bool)
    present = nhm[:, -1]
    labelled: set[str] = set()

    def once(label: str) -> str | None:
        """Each layer is named in the legend by its first line only."""
        if label in labelled:
            return None
        labelled.add(label)
        return label

    for i in np.flatnonzero(present):
        ax.plot(
            *nh[i][nhm[i]].T, color="0.45", lw=1.2, label=once("neighbours: history, box at t0")
        )
        ax.add_patch(plt.Rectangle(nh[i, -1] - [2.25, 0.9], 4.5, 1.8, color="0.6", alpha=0.6))
        if nfm[i].any():
            ax.plot(
                *nf[i][nfm[i]].T,
                color="0.45",
                lw=1.0,
                ls="--",
                label=once("neighbours: true future"),
            )
        if nbr_samples is not None:
            k_units = nbr_samples.shape[1]
            for k in range(k_units):
                ax.plot(
                    *nbr_samples[i, k].T,
                    color="tab:cyan",
                    lw=0.5,
                    alpha=0.35,
                    label=once(f"neighbours: {k_units} diffusion units each"),
                )
        if nbr_pred is not None:
            ax.plot(
                *nbr_pred[i].T,
                color="tab:blue",
                lw=1.0,
                alpha=0.9,
                label=once("neighbours: Ω's future (from the units)"),
            )
    ax.plot(*hist.T, color="k", lw=2.0, label="history (3 s)")
    ax.add_patch(
        plt.Rectangle((-2.25, -0.9), 4.5, 1.8, color="k", alpha=0.8, label="target: box at t0")
    )
    if fmask.any():
        ax.plot(*fut[fmask].T, color="tab:green", lw=2.0, label="true future")
    if modes is not None:
        probs = np.asarray(mode_probs, float)
        if names is None:
            names = mode_names(len(probs))
        order = np.argsort(-probs)
        colors = plt.cm.autumn(np.linspace(0, 0.8, len(order)))
        steps = [int(round(s * sample_hz)) - 1 for s in range(1, 6)]
        for rank, m in enumerate(order):
            alpha = 0.35 + 0.65 * probs[m] / max(probs.max(), 1e-9)
            ax.plot(
                *modes[m].T,
                color=colors[rank],
                lw=1 + 2.5 * probs[m],
                alpha=alpha,
                label=f"{names[m]}  p={probs[m]:.2f}"
                if legend_modes is None or rank < legend_modes
                else None,
            )
            if rank < top_modes and sigma is not None:
                for k in steps:
                    if k < modes.shape[1]:
                        if rank == 0 and k == steps[0]:
                            ax.plot([], [], color=colors[0], lw=0.8, label="1σ ellipses at 1-5 s")
                        _ellipse(
                            ax,
                            modes[m, k],
                            sigma[m, k, 0],
                            sigma[m, k, 1],
                            0.0 if rho is None else rho[m, k],
                            colors[rank],
                            alpha,
                        )
    if point is not None:
        ax.plot(*np.asarray(point).T, color="k", lw=1.5, ls=":", label="point (members' mean)")
    if title is None and "scene" in sample:
        title = (
            f"{sample['scene']}  agent {sample.get('agent_id', '')}  t0={sample.get('t0', 0):.1f} s"
        )
    ax.set_title(title or "")
    ax.set_xlabel("x along the target's heading (m)")
    # Lanes are a few metres wide and a 5 s future 100 m long: at equal scales a lane change
    # is a flat line. y is stretched to what is drawn, at least ±6 m around the target.
    ax.autoscale_view()
    lo, hi = ax.get_ylim()
    lo, hi = min(lo, -6.0), max(hi, 6.0)
    ax.set_ylim(lo, hi)
    # the lanes are context: drawn within the limits the trajectories set (both fixed now),
    # never widening them
    ax.set_xlim(ax.get_xlim())
    for line in lanes or ():
        ax.plot(*np.asarray(line).T, color="0.7", lw=0.8, ls="-.", label=once("lane lines"))
    ax.set_ylabel("y, left (m; stretched)")
    ax.grid(alpha=0.3)
    # beside the axes, so that no layer hides under it
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The records of a JSONL metrics file (one JSON object per line)."""
    records = []
    with open(path) as f:
        for i, line in enumerate(f):
            if line.strip():
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError:
                    raise InputError(path, f"line {i + 1}: not JSON") from None
    return records


# Validation metrics grouped by unit, so that no panel mixes metres with nats or shares.
VALIDATION_PANELS = (
    ("validation RMSE (m)", lambda k: k.startswith("val_rmse_") and k.endswith("_m")),
    ("validation displacement (m)", lambda k: k.endswith("_m")),
    ("validation NLL (nats)", lambda k: "nll" in k),
    # each head's accuracy beside the share of its majority class, which a head that always
    # says "keep" scores
    (
        "validation maneuver accuracy",
        lambda k: k.endswith("_accuracy") or k.endswith("_majority_share"),
    ),
    ("validation maneuver calibration (ECE)", lambda k: k.endswith("_ece")),
    ("validation, other", lambda k: True),
)


def group_validation_keys(keys) -> dict[str, list[str]]:
    """``{panel title: keys}``: each ``val_*`` key in the first panel of
    :data:`VALIDATION_PANELS` that takes it; empty panels are left out."""
    groups: dict[str, list[str]] = {}
    for k in sorted(keys):
        title = next(t for t, takes in VALIDATION_PANELS if takes(k))
        groups.setdefault(title, []).append(k)
    return {t: groups[t] for t, _ in VALIDATION_PANELS if t in groups}


_LABELS = {
    "loss": "loss",
    "rmse_mean_m": "mean of 1-5 s",
    "nll": "NLL",
    "ade_m": "ADE",
    "fde_m": "FDE",
    "nbr_min_ade_m": "neighbours' minADE",
    "nbr_min_fde_m": "neighbours' minFDE",
    "lat_accuracy": "lateral",
    "lon_accuracy": "longitudinal",
    "lat_majority_share": "lateral, majority class",
    "lon_majority_share": "longitudinal, majority class",
    "lat_ece": "lateral",
    "lon_ece": "longitudinal",
}


def metric_label(key: str) -> str:
    """A validation key as a reader names it: ``val_rmse_5s_m`` -> ``5 s``."""
    k = key.removeprefix("val_")
    if k.startswith("rmse_") and k.endswith("s_m") and k[5:-3].isdigit():
        return f"{k[5:-3]} s"
    if k.startswith("nll_") and k.endswith("s") and k[4:-1].isdigit():
        return f"NLL {k[4:-1]} s"
    return _LABELS.get(k, k.replace("_", " "))


def best_checkpoint_step(
    records: list[dict], best_metric: str = TrainConfig.best_metric, selection: str | None = None
) -> int | None:
    """The step of the checkpoint a run keeps as its best, from its metrics records
    (:func:`cdstraj_jax.training.summary.best_epoch`); ``None`` if nothing says."""
    from cdstraj_jax.training.summary import best_epoch

    epochs = [r for r in records if r.get("kind") == "epoch"]
    i = best_epoch(epochs, best_metric, selection)
    return None if i is None else epochs[i]["step"]


def plot_training_curves(
    path: str | os.PathLike,
    records: list[dict],
    best_metric: str = TrainConfig.best_metric,
    selection: str | None = None,
) -> None:
    """Loss per step (by stage) and validation metrics per epoch, to a PNG.

    One panel for the training loss, then one per unit (:func:`group_validation_keys`). A
    dotted line marks where a new training stage starts (MSE → NLL), and a grey line the best
    checkpoint (:func:`best_checkpoint_step`).

    Args:
        records: metrics records with ``kind`` ``"step"`` (``step``, ``loss``, ``stage``) or
            ``"epoch"`` (``step``, ``val_loss`` and any ``val_rmse_5s_m`` etc.).
        best_metric: the validation key whose minimum is marked (skipped if absent): the
            run's ``train.best_metric``.
        selection: the run's ``train.checkpoint_selection`` (``"last"``: the newest epoch is
            marked, whatever its validation).
    """
    plt = _plt()
    steps = [r for r in records if r.get("kind") == "step"]
    epochs = [r for r in records if r.get("kind") == "epoch"]
    if not steps:
        raise InputError(None, "no step records to plot")
    # a key no epoch gave a value (a metric this run does not compute) would be an empty panel
    groups = group_validation_keys(
        {k for r in epochs for k, v in r.items() if k.startswith("val_") and v is not None}
    )
    n = 1 + len(groups)
    ncols = min(n, 3)
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.8 * nrows), dpi=110)
    axes = np.atleast_1d(axes).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    stages = list(dict.fromkeys(r.get("stage", "train") for r in steps))
    for stage in stages:
        rs = [r for r in steps if r.get("stage", "train") == stage]
        axes[0].plot(
            [r["step"] for r in rs], [r["loss"] for r in rs], lw=0.8, label=f"{stage} stage"
        )
    axes[0].set_ylabel("training loss")
    # A linear axis over the central 98 % of the losses: the first steps' spike would flatten
    # the rest, and a log axis over an NLL (which goes negative) shows one tick.
    losses = np.asarray([r["loss"] for r in steps], float)
    lo, hi = np.percentile(losses, [1, 99]) if len(losses) > 1 else (losses[0], losses[0])
    pad = 0.1 * max(hi - lo, 1e-6)
    axes[0].set_ylim(lo - pad, hi + pad)
    boundaries = [
        b["step"] for a, b in itertools.pairwise(steps) if a.get("stage") != b.get("stage")
    ]
    best_step = best_checkpoint_step(records, best_metric, selection)
    for ax, (title, keys) in zip(axes[1:n], groups.items(), strict=True):
        # horizons in order, coloured light to dark, so 1 s … 5 s read as a sequence
        # (a majority share takes its head's colour, dotted)
        lines = [k for k in keys if not k.endswith("_majority_share")]
        colors = dict(zip(lines, plt.cm.viridis(np.linspace(0.0, 0.85, len(lines))), strict=True))
        for k in keys:
            rs = [r for r in epochs if r.get(k) is not None]
            head = k.replace("_majority_share", "_accuracy")
            if k == best_metric:
                style = dict(color="k", ls="--")
            elif k != head:
                style = dict(color=colors.get(head, "0.4"), ls=":")
            else:
                style = dict(color=colors[k])
            label = metric_label(k) + (" (selects the best)" if k == best_metric else "")
            ax.plot(
                [r["step"] for r in rs], [r[k] for r in rs], marker="o", ms=3, label=label, **style
            )
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(title.removeprefix("validation "))
        ax.legend(fontsize=7, ncol=2 if len(keys) > 4 else 1)
    for ax in axes[:n]:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        for b in boundaries:
            ax.axvline(b, color="k", ls=":", lw=0.8)
        if best_step is not None:
            ax.axvline(best_step, color="0.5", lw=2, alpha=0.4)
    axes[0].legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def pick_samples(arrays: dict, num: int, *, seed: int = 0) -> np.ndarray:
    """Indices of ``num`` samples worth looking at: full future, neighbours present, a mix of
    lane changes and lane keeping (deterministic for a seed)."""
    full = np.asarray(arrays["fut_mask"]).all(1)
    nbrs = np.asarray(arrays["nbr_hist_mask"])[:, :, -1].sum(1)
    good = np.flatnonzero(full & (nbrs >= 2))
    if len(good) == 0:
        good = np.flatnonzero(full) if full.any() else np.arange(len(full))
    rng = np.random.default_rng(seed)
    changing = good[np.asarray(arrays["lat_maneuver"])[good] != 0]
    keeping = good[np.asarray(arrays["lat_maneuver"])[good] == 0]
    n_change = min(len(changing), num // 2)
    pick = list(rng.permutation(changing)[:n_change]) + list(
        rng.permutation(keeping)[: num - n_change]
    )
    rest = [i for i in rng.permutation(good) if i not in set(pick)]
    pick += rest[: max(num - len(pick), 0)]
    return np.asarray(sorted(pick), dtype=np.int64)


def plot_run(
    workdir,
    data_dir,
    out_dir,
    *,
    split: str = "test",
    num: int = 4,
    seed: int = 0,
    which: str = "best",
    overwrite: bool = False,
    schedule=None,
    sampler=None,
    num_units: int | None = None,
    tracks=None,
) -> list[str]:
    """Scene PNGs of a run's predictions on ``num`` samples of ``split``, and its training
    curves; returns the written paths.

    ``tracks`` is the track table the samples were windowed from (a path); with it, each
    scene shows its lane lines (:func:`~cdstraj_jax.data.lane_lines.lane_lines`).

    ``schedule``, ``sampler`` and ``num_units`` say how the units are sampled
    (:func:`~cdstraj_jax.evaluation.evaluate.sampling`; ``None``: the run's own).

    A directory ``out_dir`` that already holds PNGs is refused unless ``overwrite``, in which
    case the figures of the same names are replaced (others are left).

    ``workdir`` may be a sequence of runs, drawn as one ensemble: its pooled mixture's modes
    (the six most probable named, each with its member), the mean point it is scored at,
    and every member's neighbour units; the training curves are the first member's.
    """
    from pathlib import Path

    import jax

    from cdstraj_jax.data.sample_dataset import SampleDataset
    from cdstraj_jax.evaluation import ensemble as ens
    from cdstraj_jax.evaluation.evaluate import load_predictor, point_fn, sampling
    from cdstraj_jax.models import cdstraj as model

    out_dir = Path(out_dir)
    if not overwrite and out_dir.is_dir() and any(out_dir.glob("*.png")):
        raise InputError(out_dir, "holds figures already; pass --overwrite to replace them")
    ds = SampleDataset(data_dir)
    # samples windowed for another model would be drawn under the wrong time axis, or fail
    # deep inside the network: refused up front, as evaluate and predict refuse them
    cfg, params, _ = load_predictor(workdir, which=which, data=ds)
    schedule, sampler, num_units = sampling(cfg, schedule, sampler, num_units)
    how = dict(schedule=schedule, sampler=sampler, num_units=num_units, return_units=True)
    arrays = ds.load(split)
    if len(arrays["agent_id"]) == 0:
        raise InputError(data_dir, f"split '{split}' has no samples")
    out_dir.mkdir(parents=True, exist_ok=True)
    idx = pick_samples(arrays, num, seed=seed)
    batch = {k: v[idx] for k, v in arrays.items()}
    batch["sample_mask"] = np.ones(len(idx), bool)
    extra: dict = {}
    if isinstance(params, ens.Ensemble):
        stacked = ens.predict_members(params, batch, jax.random.key(seed), **how)
        out = ens.pool(stacked)
        points = point_fn(params, "mode")(stacked)  # what evaluate --ensemble scores
        # every member's K units of a neighbour, member-major:
        # [E, B, N, K, F, 2] -> [B, N, E, K, F, 2] -> [B, N, E·K, F, 2]
        units_all = None
        if stacked.nbr_units is not None:
            u = np.moveaxis(np.asarray(stacked.nbr_units), 0, 2)
            units_all = u.reshape(*u.shape[:2], -1, *u.shape[4:])
        pred_mask = np.asarray(stacked.nbr_pred_mask[0]) if units_all is not None else None
        m = stacked.mu.shape[2]
        names = [f"{Path(r).name}: {n}" for r in params.runs for n in mode_names(m)]
        extra = {"names": names, "legend_modes": m}
    else:
        out = model.predict(params, batch, jax.random.key(seed), **how)
        points = units_all = pred_mask = None
        if out.nbr_units is not None:
            units_all, pred_mask = np.asarray(out.nbr_units), np.asarray(out.nbr_pred_mask)
    lanes_of = _lanes_from(tracks)
    written = []
    for j, i in enumerate(idx):
        sample = {k: v[i] for k, v in arrays.items()}
        units = None if units_all is None else units_all[j]
        if units is not None:
            units = np.where(pred_mask[j][:, None, None, None], units, np.nan)
        path = out_dir / f"scene_{split}_{j:02d}.png"
        plot_scene(
            path,
            sample,
            modes=np.asarray(out.mu[j]),
            mode_probs=np.asarray(out.mode_probs[j]),
            sigma=np.asarray(out.sigma[j]),
            rho=np.asarray(out.rho[j]),
            nbr_samples=units,
            sample_hz=cfg.data.sample_hz,
            point=None if points is None else points[j],
            lanes=lanes_of(sample),
            **extra,
        )
        written.append(str(path))
    first = workdir if isinstance(workdir, str | os.PathLike) else workdir[0]
    metrics = Path(first) / "metrics.jsonl"
    if metrics.exists():
        path = out_dir / "training_curves.png"
        plot_training_curves(
            path, read_jsonl(metrics), cfg.train.best_metric, cfg.train.checkpoint_selection
        )
        written.append(str(path))
    return written


def _lanes_from(tracks):
    """``sample -> lane lines`` from a track table's rows of the sample's scene (``None``
    tracks: none)."""
    if tracks is None:
        return lambda sample: None
    import pyarrow.compute as pc

    from cdstraj_jax.data.lane_lines import lane_lines
    from cdstraj_jax.data.schema import read_tracks

    table = read_tracks(tracks)

    def lanes(sample: dict):
        rows = table.filter(pc.equal(table["scene"], str(sample["scene"])))
        return lane_lines(
            rows["t"].to_numpy(),
            np.stack([rows["x"].to_numpy(), rows["y"].to_numpy()], axis=1),
            pc.fill_null(rows["lane"], -1).to_numpy(),  # -1: unknown
            origin=(float(sample["origin_x"]), float(sample["origin_y"])),
            rotation=float(sample["rotation"]),
            t0=float(sample["t0"]),
        )

    return lanes
