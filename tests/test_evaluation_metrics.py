"""Metrics (CS-LSTM RMSE protocol, ADE/FDE, minADE/FDE) and the CV/CA baselines."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdstraj_jax.evaluation.baselines import constant_acceleration, constant_velocity
from cdstraj_jax.evaluation.metrics import MetricAccumulator, horizon_steps


def test_horizon_steps_at_5hz():
    assert horizon_steps(5.0, 25) == {"1s": 4, "2s": 9, "3s": 14, "4s": 19, "5s": 24}


@settings(deadline=None)  # the CV baseline is the model's jitted base: its first call compiles
@given(
    v=st.tuples(st.floats(-40, 40), st.floats(-5, 5)),
    a=st.tuples(st.floats(-4, 4), st.floats(-1, 1)),
)
def test_baselines_are_exact_on_their_own_motion(v, a):
    dt = 0.2
    tau = dt * np.arange(-15, 26)
    v, a = np.asarray(v), np.asarray(a)
    cv_path = tau[:, None] * v
    ca_path = tau[:, None] * v + 0.5 * tau[:, None] ** 2 * a
    np.testing.assert_allclose(
        constant_velocity(cv_path[None, :16], 25)[0], cv_path[16:], atol=1e-3
    )
    np.testing.assert_allclose(
        constant_acceleration(ca_path[None, :16], 25, dt)[0], ca_path[16:], atol=2e-3
    )


def test_rmse_sums_over_valid_samples_then_divides():
    acc = MetricAccumulator(fut_len=25, sample_hz=5.0)
    fut = np.zeros((3, 25, 2), np.float32)
    pred = np.zeros((3, 25, 2), np.float32)
    pred[0, :, 0] = 3.0  # error 3 m everywhere
    pred[1, :, 1] = 4.0  # error 4 m everywhere
    pred[2, :, 0] = 100.0  # padding: must not count
    mask = np.ones((3, 25), bool)
    mask[1, 10:] = False  # sample 1 has only 2 s of future
    acc.add(
        pred=pred,
        fut=fut,
        fut_mask=mask,
        sample_mask=np.array([True, True, False]),
        lat=np.array([0, 1, 0]),
        lon=np.array([0, 0, 1]),
    )
    r = acc.result()
    assert r["samples"] == 2
    assert r["rmse_m"]["1s"] == pytest.approx(np.sqrt((9 + 16) / 2))
    assert r["rmse_m"]["2s"] == pytest.approx(np.sqrt((9 + 16) / 2))
    assert r["rmse_m"]["3s"] == pytest.approx(3.0)
    assert r["valid_points_by_horizon"] == {"1s": 2, "2s": 2, "3s": 1, "4s": 1, "5s": 1}
    assert r["ade_m"] == pytest.approx((25 * 3 + 10 * 4) / 35)
    assert r["fde_m"] == pytest.approx(3.0)
    assert r["rmse_by_lat_maneuver_m"]["left"]["1s"] == pytest.approx(4.0)
    assert r["rmse_by_lat_maneuver_m"]["left"]["3s"] is None
    assert r["rmse_by_lon_maneuver_m"]["braking"]["1s"] is None
    # the components in the target's frame, and their signed means (the padding never counts)
    assert r["rmse_along_m"]["1s"] == pytest.approx(np.sqrt(9 / 2))
    assert r["rmse_across_m"]["1s"] == pytest.approx(np.sqrt(16 / 2))
    assert r["bias_along_m"]["1s"] == pytest.approx(1.5)
    assert r["bias_across_m"]["2s"] == pytest.approx(2.0)
    assert r["bias_along_m"]["3s"] == pytest.approx(3.0) and r["bias_across_m"]["3s"] == 0.0
    for h in ("1s", "3s"):
        assert r["rmse_along_m"][h] ** 2 + r["rmse_across_m"][h] ** 2 == pytest.approx(
            r["rmse_m"][h] ** 2
        )


def test_neighbour_min_ade_fde_takes_best_of_k():
    acc = MetricAccumulator(fut_len=4, sample_hz=1.0)
    nbr_fut = np.zeros((1, 2, 4, 2))
    mask = np.zeros((1, 2, 4), bool)
    mask[0, 0] = True  # only neighbour 0 has a future
    samples = np.zeros((1, 2, 3, 4, 2))
    samples[0, 0, 0, :, 0] = 2.0
    samples[0, 0, 1, :, 0] = 1.0  # the best of K
    samples[0, 0, 2, :, 0] = 5.0
    acc.add_neighbours(
        samples=samples, nbr_fut=nbr_fut, nbr_fut_mask=mask, sample_mask=np.array([True])
    )
    acc.add(
        pred=np.zeros((1, 4, 2)),
        fut=np.zeros((1, 4, 2)),
        fut_mask=np.ones((1, 4), bool),
        sample_mask=np.array([True]),
    )
    r = acc.result()
    assert r["nbr_min_ade_m"] == pytest.approx(1.0)
    assert r["nbr_min_fde_m"] == pytest.approx(1.0)


def test_maneuver_calibration_ece_reliability_and_majority_share():
    acc = MetricAccumulator(fut_len=5, sample_hz=1.0)
    lat_probs = np.array(
        [[0.95, 0.03, 0.02], [0.95, 0.03, 0.02], [0.25, 0.55, 0.20], [0.30, 0.15, 0.55], [1, 0, 0]]
    )
    lat = np.array([0, 1, 1, 2, 0])  # hit, miss, hit, hit; the fifth is padding
    zeros = np.zeros((5, 5, 2))
    acc.add(
        pred=zeros,
        fut=zeros,
        fut_mask=np.ones((5, 5), bool),
        sample_mask=np.array([True, True, True, True, False]),
        lat=lat,
        lon=np.zeros(5, int),
        lat_pred=lat_probs.argmax(-1),
        lon_pred=np.zeros(5, int),
        lat_probs=lat_probs,
        lon_probs=np.tile([0.7, 0.3], (5, 1)),
    )
    r = acc.result()
    # bins [0.9, 1): 2 windows, accuracy 0.5 at confidence 0.95; [0.5, 0.6): 2, 1.0 at 0.55
    assert r["lat_ece"] == pytest.approx(2 / 4 * 0.45 + 2 / 4 * 0.45)
    assert r["lat_majority_share"] == pytest.approx(2 / 4)  # class 1, twice of four
    rel = {tuple(round(e, 1) for e in b["bin"]): b for b in r["lat_reliability"]}
    assert set(rel) == {(0.5, 0.6), (0.9, 1.0)}
    assert rel[(0.9, 1.0)]["windows"] == 2 and rel[(0.9, 1.0)]["accuracy"] == 0.5
    assert rel[(0.5, 0.6)]["confidence"] == pytest.approx(0.55)
    # always "normal" at 0.7: right every time, so under-confident by 0.3
    assert r["lon_majority_share"] == 1.0 and r["lon_ece"] == pytest.approx(0.3)
