"""The vehicle-clustered paired bootstrap (cdstraj_jax.evaluation.significance)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation.metrics import MetricAccumulator
from cdstraj_jax.evaluation.significance import (
    PointErrors,
    cluster_sums,
    collect_errors,
    compare,
    load_errors,
    make_paired_bootstrap,
    rmse_by_horizon,
    save_errors,
)

F, HZ = 25, 5.0


def errors(sq, mask=None, agents=None, scene="s"):
    n = len(sq)
    return PointErrors(
        sq=np.asarray(sq, np.float64),
        mask=np.ones((n, F), bool) if mask is None else mask,
        scene=np.array([scene] * n, object),
        agent_id=np.arange(n) if agents is None else np.asarray(agents),
        t0=np.arange(n) * 0.1,
    )


def random_errors(seed, n=60, vehicles=12):
    rng = np.random.default_rng(seed)
    mask = rng.random((n, F)) < 0.8
    sq = np.where(mask, rng.gamma(2.0, 1.0, (n, F)), 0.0)
    return errors(sq, mask, rng.integers(0, vehicles, n))


def test_collect_errors_drops_padding_and_matches_the_accumulator():
    rng = np.random.default_rng(0)
    batches, acc = [], MetricAccumulator(F, HZ)
    for b in range(3):
        batch = {
            "fut": rng.normal(size=(4, F, 2)).astype(np.float32),
            "fut_mask": rng.random((4, F)) < 0.7,
            "sample_mask": np.array([True, True, True, b < 2]),
            "scene": np.array(["a", "b", "a", "b"], object),
            "agent_id": np.array([1, 1, 2, 3]),
            "t0": np.full(4, float(b)),
        }
        pred = rng.normal(size=(4, F, 2)).astype(np.float32)
        batches.append((batch, pred))
        acc.add(
            pred=pred,
            fut=batch["fut"],
            fut_mask=batch["fut_mask"],
            sample_mask=batch["sample_mask"],
        )
    e = collect_errors(batches)
    assert e.sq.shape == (11, F) and e.mask.shape == (11, F)
    assert not e.sq[~e.mask].any()
    _, s, n = cluster_sums(e)
    assert s.shape[0] == 4  # a/1, b/1, a/2, b/3 (b/3 is padding only in the last batch)
    ref = acc.result()["rmse_m"]
    for h, k in (("1s", 4), ("3s", 14), ("5s", 24)):
        np.testing.assert_allclose(np.sqrt(s[:, k].sum() / n[:, k].sum()), ref[h], rtol=1e-12)


def test_point_estimates_are_the_tables_rmse():
    a, b = random_errors(1), random_errors(1)
    b = errors(a.sq * 2.25, a.mask, a.agent_id)
    r = compare(a, b, jax.random.key(0), sample_hz=HZ, num_resamples=200)
    h = r["horizons"]["5s"]
    np.testing.assert_allclose(h["rmse_a_m"], np.sqrt(a.sq[:, 24].sum() / a.mask[:, 24].sum()))
    # B's squared errors are 2.25× A's in every window, so RMSE_B = 1.5 RMSE_A in every
    # resample and the gain is exactly 1 − 1/1.5 with a zero-width interval.
    for name, h in r["horizons"].items():
        np.testing.assert_allclose(h["rmse_b_m"], 1.5 * h["rmse_a_m"], rtol=1e-12, err_msg=name)
        np.testing.assert_allclose(h["gain_ci"], [1 / 3, 1 / 3], rtol=1e-6, err_msg=name)
        assert h["p_gain_le_0"] == 0.0
        assert h["rmse_a_ci_m"][0] < h["rmse_a_m"] < h["rmse_a_ci_m"][1]


def test_a_predictor_against_itself_has_zero_gain():
    a = random_errors(2)
    r = compare(a, a, jax.random.key(1), sample_hz=HZ, num_resamples=100)
    for h in r["horizons"].values():
        assert h["gain"] == 0.0 and h["gain_ci"] == [0.0, 0.0] and h["p_gain_le_0"] == 1.0


def test_resampling_vehicles_widens_the_interval_of_overlapping_windows():
    """Ten identical windows per vehicle carry one vehicle's information, not ten."""
    rng = np.random.default_rng(3)
    per_vehicle = rng.gamma(2.0, 1.0, (40, F))
    sq = np.repeat(per_vehicle, 10, axis=0)
    clustered = errors(sq, agents=np.repeat(np.arange(40), 10))
    independent = errors(sq)
    ref = errors(np.ones_like(sq), agents=clustered.agent_id)
    ref_i = errors(np.ones_like(sq))
    key = jax.random.key(2)
    wc = compare(clustered, ref, key, sample_hz=HZ, num_resamples=1000)["horizons"]["3s"]
    wi = compare(independent, ref_i, key, sample_hz=HZ, num_resamples=1000)["horizons"]["3s"]
    width = lambda h: h["rmse_a_ci_m"][1] - h["rmse_a_ci_m"][0]  # noqa: E731
    assert wc["clusters"] == 40 and wi["clusters"] == 400
    # sqrt(10) ≈ 3.2 in expectation; 2 leaves room for the Monte-Carlo error.
    assert width(wc) > 2.0 * width(wi)


def test_same_key_same_intervals_and_another_key_other_ones():
    a, b = random_errors(4), random_errors(5)
    b = errors(b.sq, a.mask, a.agent_id)
    r1 = compare(a, b, jax.random.key(7), sample_hz=HZ, num_resamples=300)
    r2 = compare(a, b, jax.random.key(7), sample_hz=HZ, num_resamples=300)
    r3 = compare(a, b, jax.random.key(8), sample_hz=HZ, num_resamples=300)
    assert r1 == r2
    assert r1["horizons"]["2s"]["gain_ci"] != r3["horizons"]["2s"]["gain_ci"]


def test_the_bootstrap_compiles_once_per_shape():
    boot = make_paired_bootstrap(37)
    assert make_paired_bootstrap(37) is boot  # cached per R, so other tests may have traced it
    before = boot._cache_size()
    s, n = np.ones((1, 7, F)), np.ones((7, F))
    for seed in range(3):
        ra, rb = boot(jax.random.key(seed), s, 2 * s, n)
        assert ra.shape == rb.shape == (37, F)
        np.testing.assert_allclose(rb, np.sqrt(2.0) * ra, rtol=1e-6)
    assert boot._cache_size() <= before + 1
    after = boot._cache_size()
    boot(jax.random.key(0), np.ones((3, 7, F)), s, n)  # another group size: one more trace
    assert boot._cache_size() == after + 1
    boot(jax.random.key(5), np.ones((3, 7, F)), s, n)
    assert boot._cache_size() == after + 1


def test_horizon_without_true_positions_is_none():
    a = random_errors(6)
    mask = a.mask.copy()
    mask[:, 20:] = False
    a = errors(np.where(mask, a.sq, 0.0), mask, a.agent_id)
    r = compare(a, a, jax.random.key(0), sample_hz=HZ, num_resamples=20)
    assert r["horizons"]["5s"] is None and r["horizons"]["4s"] is not None


def test_refuses_other_windows_and_bad_settings():
    a = random_errors(7)
    other = errors(a.sq, a.mask, a.agent_id + 1)
    with pytest.raises(InputError, match="same windows"):
        compare(a, other, jax.random.key(0), sample_hz=HZ)
    with pytest.raises(InputError, match="level"):
        compare(a, a, jax.random.key(0), sample_hz=HZ, level=1.5)
    with pytest.raises(InputError, match="resamples"):
        compare(a, a, jax.random.key(0), sample_hz=HZ, num_resamples=0)
    with pytest.raises(InputError, match="empty"):
        collect_errors([])


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), perm_seed=st.integers(0, 2**16))
def test_the_window_order_does_not_matter(seed, perm_seed):
    a, b = random_errors(seed), random_errors(seed + 1)
    b = errors(b.sq, a.mask, a.agent_id)
    p = np.random.default_rng(perm_seed).permutation(len(a.sq))
    shuffle = lambda e: errors(e.sq[p], e.mask[p], e.agent_id[p])  # noqa: E731
    key = jax.random.key(3)
    r = compare(a, b, key, sample_hz=HZ, num_resamples=64)
    rp = compare(shuffle(a), shuffle(b), key, sample_hz=HZ, num_resamples=64)
    for name, h in r["horizons"].items():
        for k, v in h.items():
            np.testing.assert_allclose(rp["horizons"][name][k], v, rtol=1e-9, err_msg=f"{name} {k}")


def test_resamples_without_a_true_position_and_an_exact_reference_are_left_out():
    """Two vehicles, one with a 5 s truth: a quarter of resamples draw only the other one."""
    mask = np.ones((2, F), bool)
    mask[1, 24] = False
    a = errors(np.where(mask, 1.0, 0.0), mask)
    exact = errors(np.zeros((2, F)), mask)
    r = compare(a, exact, jax.random.key(0), sample_hz=HZ, num_resamples=400)
    h = r["horizons"]["5s"]
    assert h["clusters"] == 1 and 250 < h["resamples_scored"] < 350
    assert h["rmse_a_ci_m"] == [1.0, 1.0] and h["rmse_b_m"] == 0.0
    assert h["gain"] is None and h["gain_ci"] is None and h["p_gain_le_0"] is None
    assert r["horizons"]["1s"]["resamples_scored"] == 400


def test_a_group_scores_the_mean_of_its_members_rmse():
    x = random_errors(8)
    four = errors(4.0 * x.sq, x.mask, x.agent_id)  # RMSE exactly 2× x's
    ref = errors(2.25 * x.sq, x.mask, x.agent_id)  # 1.5× x's: the mean of 1× and 2×
    r = compare([x, four], ref, jax.random.key(0), sample_hz=HZ, num_resamples=300)
    single = compare(x, ref, jax.random.key(0), sample_hz=HZ, num_resamples=300)
    for name, h in r["horizons"].items():
        np.testing.assert_allclose(h["rmse_a_m"], h["rmse_b_m"], rtol=1e-12, err_msg=name)
        # The bootstrap runs in float32 (JAX's default): a few ulp of a ratio near 1.
        np.testing.assert_allclose(h["gain_ci"], [0.0, 0.0], atol=1e-6, err_msg=name)
        # The group's interval is 1.5× the single member's: both scale with the same draws.
        s = single["horizons"][name]
        np.testing.assert_allclose(h["rmse_a_ci_m"], np.multiply(s["rmse_a_ci_m"], 1.5), rtol=1e-6)
    with pytest.raises(InputError, match="at least one"):
        compare([], ref, jax.random.key(0), sample_hz=HZ)
    other = errors(x.sq, x.mask, x.agent_id + 1)
    with pytest.raises(InputError, match="same windows"):
        compare([x, other], ref, jax.random.key(0), sample_hz=HZ)


def test_error_files_round_trip_and_give_the_tables_rmse(tmp_path):
    e = random_errors(7)
    path = tmp_path / "run.errors.npz"
    save_errors(path, e, HZ)
    got, hz = load_errors(path)
    assert hz == HZ and not list(tmp_path.glob(".*"))  # no temporary file left behind
    for k in ("sq", "mask", "agent_id", "t0"):
        np.testing.assert_array_equal(getattr(got, k), getattr(e, k))
        assert getattr(got, k).dtype == getattr(e, k).dtype, k
    assert list(got.scene) == list(e.scene)
    rmse = rmse_by_horizon(got, HZ)
    np.testing.assert_allclose(rmse["5s"], np.sqrt(e.sq[:, 24].sum() / e.mask[:, 24].sum()))
    # the same windows as the original: the bootstrap takes one against the other
    r = compare(got, e, jax.random.key(0), sample_hz=HZ, num_resamples=10)
    assert r["horizons"]["5s"]["gain"] == 0.0


def test_rmse_by_horizon_is_none_without_true_positions():
    mask = np.ones((3, F), bool)
    mask[:, 24] = False
    e = errors(np.where(mask, 1.0, 0.0), mask)
    r = rmse_by_horizon(e, HZ)
    assert r["5s"] is None and r["1s"] == 1.0


def test_a_broken_error_file_names_the_file_and_field(tmp_path):
    bad = tmp_path / "bad.errors.npz"
    bad.write_text("not an archive")
    with pytest.raises(InputError, match="bad.errors.npz: not a per-window error file"):
        load_errors(bad)
    e = random_errors(3)
    np.savez(bad, sq=e.sq, mask=e.mask, scene=e.scene.astype(str), agent_id=e.agent_id, t0=e.t0)
    with pytest.raises(InputError, match="field 'sample_hz': missing"):
        load_errors(bad)
    np.savez(
        bad,
        sq=e.sq,
        mask=e.mask,
        scene=e.scene.astype(str),
        agent_id=e.agent_id[:-1],
        t0=e.t0,
        sample_hz=HZ,
    )
    with pytest.raises(InputError, match=r"field 'agent_id': shape \(59,\), 'sq' has 60 windows"):
        load_errors(bad)
    np.savez(
        bad,
        sq=e.sq,
        mask=e.mask.astype(float),
        scene=e.scene.astype(str),
        agent_id=e.agent_id,
        t0=e.t0,
        sample_hz=HZ,
    )
    with pytest.raises(InputError, match="field 'mask': float64"):
        load_errors(bad)
    np.save(tmp_path / "lone.npy", e.sq)
    (tmp_path / "lone.npy").rename(bad)
    with pytest.raises(InputError, match="bad.errors.npz: not a per-window error file"):
        load_errors(bad)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "run.errors.npz"
    save_errors(path, random_errors(1), HZ)
    before = path.read_bytes()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(OSError, match="disk full"):
        save_errors(path, random_errors(2), HZ)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["run.errors.npz"]
