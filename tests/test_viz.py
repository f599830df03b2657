"""Plots: a real window with made-up predictions, and training curves, as PNGs."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from cdstraj_jax.config import DataConfig  # noqa: E402
from cdstraj_jax.data.windows import grid_scene, iter_scene_rows, scene_samples  # noqa: E402
from cdstraj_jax.viz import (  # noqa: E402
    best_checkpoint_step,
    group_validation_keys,
    plot_scene,
    plot_training_curves,
)
from tests.conftest import build_tracks, straight_agent  # noqa: E402


def png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_scene_plot(tmp_path):
    agents = [straight_agent(1, x0=0.0, lane=2), straight_agent(2, x0=12.0, lane=1)]
    rows = next(iter_scene_rows(build_tracks(agents)))
    s = scene_samples(grid_scene(rows, DataConfig()), DataConfig())
    one = {k: v[0] for k, v in s.items()}
    rng = np.random.default_rng(0)
    modes = np.cumsum(rng.normal([2.0, 0.0], 0.1, size=(6, 25, 2)), axis=1)
    out = tmp_path / "scene.png"
    plot_scene(
        out,
        one,
        modes=modes,
        mode_probs=np.array([0.5, 0.2, 0.1, 0.1, 0.05, 0.05]),
        sigma=np.full((6, 25, 2), 0.5),
        rho=np.zeros((6, 25)),
        nbr_samples=rng.normal(size=(39, 4, 25, 2)),
    )
    w, h = png_size(out)
    assert w > 800 and h > 300


def test_training_curves(tmp_path):
    records = [
        {"kind": "step", "step": i, "loss": 10.0 / (i + 1), "stage": "mse"} for i in range(20)
    ]
    records += [{"kind": "epoch", "step": 10 * e, "val_loss": 1.0 / (e + 1)} for e in range(3)]
    out = tmp_path / "curves.png"
    plot_training_curves(out, records)
    assert png_size(out)[0] > 800


def test_the_marked_best_checkpoint_follows_the_runs_selection():
    records = [{"kind": "step", "step": i, "loss": 1.0} for i in range(1, 31)]
    records += [
        {"kind": "epoch", "step": 10 * e, "val_rmse_mean_m": v}
        for e, v in [(1, 2.0), (2, 1.0), (3, 1.5)]
    ]
    assert best_checkpoint_step(records) == 20  # the lowest validation
    assert best_checkpoint_step(records, selection="val") == 20
    assert best_checkpoint_step(records, selection="last") == 30  # the newest epoch
    # A refit run logs a bare epoch record at every epoch's end; steps past the last one (an
    # interrupted epoch) have no checkpoint behind them.
    no_val = [r for r in records if r["kind"] == "step"]
    no_val += [{"kind": "epoch", "step": 10 * e, "epoch": e} for e in (1, 2)]
    assert best_checkpoint_step(no_val) is None
    assert best_checkpoint_step(no_val, selection="last") == 20


def test_validation_panels_never_mix_units():
    keys = [
        "val_rmse_5s_m",
        "val_rmse_1s_m",
        "val_rmse_mean_m",
        "val_ade_m",
        "val_nbr_min_fde_m",
        "val_nll",
        "val_lat_accuracy",
        "val_lon_accuracy",
        "val_lat_majority_share",
        "val_lon_ece",
        "val_loss",
    ]
    assert group_validation_keys(keys) == {
        "validation RMSE (m)": ["val_rmse_1s_m", "val_rmse_5s_m", "val_rmse_mean_m"],
        "validation displacement (m)": ["val_ade_m", "val_nbr_min_fde_m"],
        "validation NLL (nats)": ["val_nll"],
        "validation maneuver accuracy": [
            "val_lat_accuracy",
            "val_lat_majority_share",
            "val_lon_accuracy",
        ],
        "validation maneuver calibration (ECE)": ["val_lon_ece"],
        "validation, other": ["val_loss"],
    }
    assert group_validation_keys(["val_nll"]) == {"validation NLL (nats)": ["val_nll"]}


def test_training_curves_with_every_panel_and_a_stage_change(tmp_path):
    records = [
        {"kind": "step", "step": i, "loss": 10.0 / (i + 1), "stage": "mse" if i < 10 else "nll"}
        for i in range(20)
    ]
    records += [
        {
            "kind": "epoch",
            "step": 5 * e,
            "val_rmse_1s_m": 1.0,
            "val_rmse_mean_m": 3.0 - e,
            "val_ade_m": 2.0,
            "val_nll": None if e == 0 else 1.0,  # the MSE stage has no NLL
            "val_lat_accuracy": 0.9,
            "val_lat_majority_share": 0.85,
        }
        for e in range(4)
    ]
    out = tmp_path / "curves.png"
    plot_training_curves(out, records)
    w, h = png_size(out)
    assert w > 1500 and h > 700  # 2 rows of 3 panels


def test_metric_labels_read_as_a_person_names_them():
    from cdstraj_jax.viz import metric_label

    assert [metric_label(k) for k in ("val_rmse_5s_m", "val_rmse_mean_m", "val_lat_accuracy")] == [
        "5 s",
        "mean of 1-5 s",
        "lateral",
    ]
    assert metric_label("val_nll_3s") == "NLL 3 s" and metric_label("val_odd_key") == "odd key"
    assert metric_label("val_lon_majority_share") == "longitudinal, majority class"


def test_a_metric_without_values_gets_no_panel(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from cdstraj_jax import viz

    seen = {}
    group = viz.group_validation_keys
    monkeypatch.setattr(
        viz, "group_validation_keys", lambda keys: seen.setdefault("g", group(keys))
    )
    records = [{"kind": "step", "step": s, "loss": 1.0 / s, "stage": "mse"} for s in range(1, 5)]
    records += [{"kind": "epoch", "step": 4, "val_rmse_1s_m": 0.5, "val_nbr_min_fde_m": None}]
    viz.plot_training_curves(tmp_path / "c.png", records)
    assert seen["g"] == {"validation RMSE (m)": ["val_rmse_1s_m"]}
