"""How many history frames the constant-velocity base should average over.

The model predicts residuals to a constant-velocity (CV) extrapolation of the target's and the
neighbours' histories (``model.residual_to_cv``); ``model.cv_lookback_frames`` sets over how
many frames its velocity is averaged (:func:`cdstraj_jax.models.geometry.constant_velocity`).
This script scores that extrapolation alone, as a predictor, on every split of a sample
directory and for several lookbacks, with the same evaluator as the models (RMSE over the
windows with a true position at each horizon). It also splits the 5 s error into the agent
frame's longitudinal (x, forward) and lateral (y, left) parts.

Choose the lookback on the training (or validation) split, never on test.

Usage:
    python benchmarks/cv_lookback.py --data runs/reproduce/us101/samples [--lookbacks 1 2 3 5]
        [--splits train val test]
"""

from __future__ import annotations

import argparse

import numpy as np

from cdstraj_jax.data.dataset import SampleDataset
from cdstraj_jax.evaluation.metrics import MetricAccumulator


def score(ds: SampleDataset, split: str, lookback: int, fut_len: int, sample_hz: float) -> dict:
    """RMSE of the model's CV base on ``split``.

    Returns:
        ``{"windows", "windows_5s", "rmse_m": {"1s": ...}, "x_5s_m", "y_5s_m"}``: metres;
        the x/y parts are the RMSE of each agent-frame coordinate at the last future frame,
        over the ``windows_5s`` windows that have one.
    """
    import jax.numpy as jnp

    from cdstraj_jax.models.geometry import constant_velocity

    acc = MetricAccumulator(fut_len, sample_hz)
    sq_xy, n_last = np.zeros(2), 0
    for batch in ds.batches(split, 1024, shuffle=False, pad=False):
        pred = np.asarray(
            constant_velocity(
                jnp.asarray(batch["hist"], jnp.float32),
                jnp.asarray(batch["hist_mask"], bool),
                fut_len,
                lookback,
            )
        )
        acc.add(
            pred=pred,
            fut=batch["fut"],
            fut_mask=batch["fut_mask"],
            sample_mask=batch["sample_mask"],
        )
        last = np.asarray(batch["fut_mask"], bool)[:, -1] & np.asarray(batch["sample_mask"], bool)
        err = pred[last, -1] - np.asarray(batch["fut"], np.float64)[last, -1]
        sq_xy += (err**2).sum(0)
        n_last += int(last.sum())
    res = acc.result()
    x, y = np.sqrt(sq_xy / n_last) if n_last else (None, None)
    return {
        "windows": res["samples"],
        "windows_5s": n_last,
        "rmse_m": res["rmse_m"],
        "x_5s_m": None if x is None else float(x),
        "y_5s_m": None if y is None else float(y),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="sample directory (cdstraj windows)")
    p.add_argument("--lookbacks", type=int, nargs="+", default=[1, 2, 3, 5])
    p.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    args = p.parse_args(argv)
    ds = SampleDataset(args.data)
    dc = ds.data_config  # the windowing the samples were written with
    print(
        "| split (windows, with 5 s) | lookback (frames) | 1 s | 2 s | 3 s | 4 s | 5 s | mean "
        "| x at 5 s | y at 5 s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    for split in args.splits:
        for lb in args.lookbacks:
            r = score(ds, split, lb, dc.fut_len, dc.sample_hz)
            vals = [v for v in r["rmse_m"].values() if v is not None]
            cells = [fmt(v) for v in r["rmse_m"].values()]
            print(
                f"| {split} ({r['windows']}, {r['windows_5s']}) | {lb} | {' | '.join(cells)} "
                f"| {fmt(float(np.mean(vals)))} | {fmt(r['x_5s_m'])} | {fmt(r['y_5s_m'])} |"
            )


if __name__ == "__main__":
    main()
