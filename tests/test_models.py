"""The CDSTraj network: shapes, golden parameter counts, masking, permutation invariance,
gradients, jit, no recompile, and the data pipeline's batches.

Tiny configs keep compile times down; the golden counts of the default config are computed with
``jax.eval_shape`` (nothing allocated or compiled).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdstraj_jax import diffusion, models
from cdstraj_jax.config import (
    ABLATIONS,
    Config,
    DataConfig,
    ablation,
    override,
)
from cdstraj_jax.diffusion import TIMESTEP_SPACINGS
from cdstraj_jax.errors import InputError
from cdstraj_jax.models import cdstraj as cdstraj_module
from cdstraj_jax.training import losses
from tests.helpers import TINY, assert_outputs_close, synthetic_batch, train_inputs

# Golden parameter counts of the default config (the STDAN/BAT sizes) and its ablations.
GOLDEN = {
    "F": 1_114_752,
    "A": 251_818,
    "B": 1_092_032,
    "C": 1_052_480,
    "D": 1_052_480,
    "E": 1_111_867,
    "G": 1_029_760,  # B and D together: F − 22,720 − 62,272
}

INFER = models.default_sampling(TINY)
"""How a tiny model samples at inference (its config's schedule, sampler and K)."""
TRAIN = models.default_sampling(TINY, train=True)
"""... and in training (``diffusion.train_units``)."""


def run(params, batch, key, **kw):
    """``predict`` with the static arguments every tiny-config test shares (one compile)."""
    return models.predict(params, batch, key, return_units=True, **{**INFER, **kw})


@jax.jit
def train_apply(params, x, key):
    return models.apply(params, x, key=key, train=True, **TRAIN)


@jax.jit
def total_and_nll_grads(params, x):
    """Gradients of the training objective and of the target's NLL alone (one compile)."""

    def terms(p):
        out = models.apply(p, x, key=jax.random.key(0), train=True, **TRAIN)
        total, parts = losses.total_loss(out, x)
        return jnp.stack([total, parts["nll"]])

    jac = jax.jacrev(terms)(params)
    return jax.tree.map(lambda g: g[0], jac), jax.tree.map(lambda g: g[1], jac)


def expected_param_count(cfg: Config) -> int:
    """The parameter count derived by hand from the architecture (docs/architecture.md)."""
    m, d = cfg.model, cfg.data
    e, dim, hd, f2 = m.embed_dim, m.encoder_dim, m.decoder_dim, 2 * d.fut_len

    def lstm(i, h):
        return 4 * h * (i + h + 1)

    def gated(q, kv):
        inner = m.num_heads * m.head_dim
        return (q * inner + inner) + 2 * (kv * inner + inner) + 2 * (inner * q + q) + 2 * q

    n = 3 * e  # state embedding 2 -> E
    n += lstm(e, dim) if m.use_temporal_encoder else e * dim + dim
    n += gated(dim, dim) * (int(m.use_spatial_encoder) + int(m.use_st_fusion))
    if m.use_diffusion:
        c, ff = m.context_dim, m.context_ffn_dim
        n += 3 * d.hist_len * c + c + c  # token map, target type embedding
        n += m.context_layers * (4 * c + 4 * (c * c + c) + (c * ff + ff) + (ff * c + c))
        n += 2 * c  # final layer norm
        dims = (f2, *m.denoiser_hidden, f2)
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            n += a * b + 2 * b + 2 * c * b + 2 * m.time_embed_dim * b
        o = m.omega_dim
        n += (f2 * o + o) + 2 * (o * o + o) + (o * f2 + f2)  # Ω
        n += (2 * f2 * dim + dim) + (dim * dim + dim) + gated(dim, dim)  # confidence fusion
    if m.use_maneuver_decoder:
        n += 5 * dim + 5 + lstm(dim + 5, hd) + 5 * hd + 5
    else:
        n += lstm(dim, hd) + 5 * hd + 5
    return n


@pytest.fixture(scope="module")
def tiny_params():
    return models.init(jax.random.key(0), TINY)


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(4)


TARGET_FIELDS = ["mode_log_probs", "lat_log_probs", "lon_log_probs", "mu", "sigma", "rho"]


# --------------------------------------------------------------------------------------------


def test_golden_parameter_counts_default_config():
    for name, golden in GOLDEN.items():
        cfg = ablation(Config(), name)
        shapes = jax.eval_shape(lambda k, c=cfg: models.init(k, c), jax.random.key(0))
        assert models.param_count(shapes) == golden == expected_param_count(cfg), name
    assert set(GOLDEN) == set(ABLATIONS)


def test_output_shapes_and_ranges(tiny_params, batch):
    b, n, f = 4, 39, 25
    out = run(tiny_params, batch, jax.random.key(1))
    k = TINY.diffusion.num_units
    assert out.mode_log_probs.shape == (b, 6)
    assert out.lat_log_probs.shape == (b, 3) and out.lon_log_probs.shape == (b, 2)
    assert out.mu.shape == out.sigma.shape == (b, 6, f, 2) and out.rho.shape == (b, 6, f)
    assert out.nbr_pred.shape == out.nbr_spread.shape == (b, n, f, 2)
    assert out.nbr_pred_mask.shape == (b, n) and out.nbr_units.shape == (b, n, k, f, 2)
    assert out.eps_loss is None
    np.testing.assert_allclose(np.asarray(out.mode_probs.sum(-1)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(out.mode_probs.reshape(b, 3, 2)),
        np.asarray(out.lat_probs[:, :, None] * out.lon_probs[:, None, :]),
        rtol=1e-5,
    )
    assert np.all(np.asarray(out.sigma) > 0) and np.all(np.abs(np.asarray(out.rho)) < 1)
    present = (batch["nbr_id"] >= 0) & batch["nbr_hist_mask"].any(-1)
    # at most diffusion.max_neighbours (4) of the 5 present neighbours, and only present ones
    mask = np.asarray(out.nbr_pred_mask)
    assert np.all(mask.sum(1) == 4) and not np.any(mask & ~present)
    assert np.all(np.asarray(out.nbr_pred)[~mask] == 0)
    # the K units are different samples, and the spread is their deviation
    units = np.asarray(out.nbr_units)[mask]
    assert np.all(units.std(axis=1).mean(axis=(-1, -2)) > 0)
    # the diffused neighbours are the nearest ones
    last = batch["nbr_hist"][:, :, -1]
    dist = np.where(present, np.linalg.norm(last, axis=-1), np.inf)
    for i in range(b):
        assert set(np.flatnonzero(mask[i])) == set(np.argsort(dist[i])[:4])


def test_train_outputs_have_eps_loss(tiny_params, batch):
    out = train_apply(tiny_params, train_inputs(batch), jax.random.key(0))
    assert out.eps_loss.shape == () and np.isfinite(float(out.eps_loss))
    assert out.nbr_units is None


def _remove_slot(batch, i, slot):
    out = {k: v.copy() for k, v in batch.items()}
    out["nbr_id"][i, slot] = -1
    for k in ("nbr_hist", "nbr_hist_mask", "nbr_fut", "nbr_fut_mask"):
        out[k][i, slot] = 0
    return out


def test_masked_neighbours_change_nothing(tiny_params, batch):
    rng = np.random.default_rng(5)
    i = 1
    present = np.flatnonzero(batch["nbr_id"][i] >= 0)
    empty = np.flatnonzero(batch["nbr_id"][i] < 0)
    removed = _remove_slot(batch, i, present[0])
    masked = {k: v.copy() for k, v in batch.items()}
    # (1) a present neighbour whose masks are all False (content and id left in place);
    masked["nbr_hist_mask"][i, present[0]] = False
    masked["nbr_fut_mask"][i, present[0]] = False
    # (2) garbage (NaN, huge values) in empty slots and in masked steps of present ones;
    for s in empty[:5]:
        masked["nbr_hist"][i, s] = rng.normal(size=(16, 2)) * 1e3
        masked["nbr_fut"][i, s] = np.nan
        masked["nbr_id"][i, s] = -1
    masked["nbr_hist_mask"][i, empty[5]] = True  # steps valid but the slot has no id
    masked["nbr_hist"][i, empty[5]] = 7.0
    p1 = present[1]
    if not masked["nbr_hist_mask"][i, p1, 0]:
        masked["nbr_hist"][i, p1, 0] = np.nan
    masked["nbr_fut"][i, p1][~masked["nbr_fut_mask"][i, p1]] = np.nan
    masked["fut"][i][~masked["fut_mask"][i]] = np.nan  # and the target's masked future steps

    key = jax.random.key(3)
    a = run(tiny_params, removed, key)
    b = run(tiny_params, masked, key)
    assert_outputs_close(a, b, atol=1e-6, rtol=1e-6)

    # the training path too: ε-loss, outputs and every loss term
    ta = train_apply(tiny_params, train_inputs(removed), key)
    tb = train_apply(tiny_params, train_inputs(masked), key)
    assert_outputs_close(ta, tb, atol=1e-6, rtol=1e-6)
    la, lb = (
        losses.loss_terms(ta, train_inputs(removed)),
        losses.loss_terms(tb, train_inputs(masked)),
    )
    for k in la:
        assert np.isfinite(float(lb[k])), k
        np.testing.assert_allclose(float(la[k]), float(lb[k]), rtol=1e-5, atol=1e-6, err_msg=k)


def test_target_without_neighbours(tiny_params, batch):
    lonely = batch
    for s in range(39):
        lonely = _remove_slot(lonely, 0, s)
    out = run(tiny_params, lonely, jax.random.key(0))
    assert np.all(np.isfinite(np.asarray(out.mu))) and not np.asarray(out.nbr_pred_mask)[0].any()
    # the other samples are unaffected by sample 0 losing its neighbours
    ref = run(tiny_params, batch, jax.random.key(0))
    np.testing.assert_allclose(np.asarray(out.mu)[1:], np.asarray(ref.mu)[1:], atol=1e-6)


def test_neighbour_slot_order_does_not_matter(tiny_params, batch):
    perm = np.random.default_rng(0).permutation(39)
    permuted = dict(batch)
    for k in ("nbr_id", "nbr_hist", "nbr_hist_mask", "nbr_fut", "nbr_fut_mask"):
        permuted[k] = batch[k][:, perm]
    key = jax.random.key(7)
    a = run(tiny_params, batch, key)
    b = run(tiny_params, permuted, key)
    assert_outputs_close(a, b, fields=TARGET_FIELDS)
    for name in ("nbr_pred", "nbr_pred_mask", "nbr_spread", "nbr_units"):
        np.testing.assert_allclose(
            np.asarray(getattr(a, name))[:, perm],
            np.asarray(getattr(b, name)),
            atol=1e-5,
            err_msg=name,
        )


def test_predict_does_not_recompile_for_a_second_batch(tiny_params):
    b1, b2 = synthetic_batch(4, seed=1), synthetic_batch(4, seed=2, occupied=9)
    o1 = run(tiny_params, b1, jax.random.key(0))
    traces = cdstraj_module.TRACE_COUNTS["predict"]
    o2 = run(tiny_params, b2, jax.random.key(1))
    o3 = run(tiny_params, b1, jax.random.key(2))
    assert cdstraj_module.TRACE_COUNTS["predict"] == traces
    assert not np.allclose(np.asarray(o1.mu), np.asarray(o2.mu))
    assert not np.allclose(np.asarray(o1.nbr_units), np.asarray(o3.nbr_units))


def test_predict_is_deterministic_in_the_key_and_samplers_run(tiny_params, batch):
    a = run(tiny_params, batch, jax.random.key(0))
    b = run(tiny_params, batch, jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(a.nbr_units), np.asarray(b.nbr_units))
    traces = cdstraj_module.TRACE_COUNTS["predict"]
    d = run(
        tiny_params,
        batch,
        jax.random.key(0),
        sampler=diffusion.DDPM(),
    )
    assert cdstraj_module.TRACE_COUNTS["predict"] == traces + 1  # another sampler: a new trace
    assert np.all(np.isfinite(np.asarray(d.nbr_pred)))
    assert not np.allclose(np.asarray(a.nbr_units), np.asarray(d.nbr_units))


def test_gradients_reach_every_parameter(tiny_params, batch):
    """Every parameter gets a gradient from the objective; the target's NLL trains Ω and the
    fusion but never the denoiser or its context encoder (units are sampled under
    ``stop_gradient``: the ε-loss alone trains those, the documented training path)."""
    grads, nll_grads = total_and_nll_grads(tiny_params, train_inputs(batch))
    flat = jax.tree_util.tree_leaves_with_path(grads.state)
    assert len(flat) == len(jax.tree.leaves(tiny_params))
    dead = [jax.tree_util.keystr(p) for p, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, dead
    assert all(np.all(np.isfinite(np.asarray(g))) for _, g in flat)
    g = nll_grads.state
    norm = lambda tree: float(sum(jnp.sum(jnp.abs(v)) for v in jax.tree.leaves(tree)))  # noqa: E731
    assert norm(g["denoiser"]) == 0 and norm(g["context"]) == 0
    assert norm(g["omega"]) > 0 and norm(g["conf_fusion"]) > 0 and norm(g["spatial"]) > 0


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_every_ablation_builds_runs_and_counts(name, batch):
    cfg = ablation(TINY, name)
    params = models.init(jax.random.key(0), cfg)
    assert models.param_count(params) == expected_param_count(cfg)
    out = run(params, batch, jax.random.key(0))
    modes = 1 if name == "E" else 6
    assert out.mu.shape == (4, modes, 25, 2)
    assert (out.lat_log_probs is None) == (name == "E")
    assert (out.nbr_pred is None) == (name == "A")
    assert all(np.all(np.isfinite(np.asarray(v))) for v in jax.tree.leaves(out))
    present = cfg.model
    state = params.state
    assert ("spatial" in state) == present.use_spatial_encoder
    assert ("st_fusion" in state) == present.use_st_fusion
    assert ("lstm" in state["temporal"]) == present.use_temporal_encoder
    assert ("denoiser" in state) == present.use_diffusion


@pytest.mark.slow
@pytest.mark.parametrize("switches", [("A",), ("B", "E")])
def test_ablation_gradients_reach_every_parameter(switches, batch):
    """The parameters only ablations have (B's per-step map, E's one-mode decoder) and A's
    diffusion-free path get gradients too (B and E share one model to save a compile)."""
    cfg = TINY
    for name in switches:
        cfg = ablation(cfg, name)
    params = models.init(jax.random.key(0), cfg)
    x = train_inputs(batch)

    def loss(p):
        return losses.total_loss(models.apply(p, x, key=jax.random.key(0), train=True, **TRAIN), x)[
            0
        ]

    grads = jax.jit(jax.grad(loss))(params)
    assert all(np.any(np.asarray(g) != 0) for g in jax.tree.leaves(grads))


def test_batches_from_the_data_pipeline(tmp_path, tiny_params):
    from cdstraj_jax.data.dataset import SampleDataset, write_samples
    from tests.conftest import build_tracks, straight_agent

    agents = [
        straight_agent(
            a, x0=9.0 * a, y0=3.7 * (a % 3), lane=1 + a % 3, speed=10 + a % 4, frames=range(0, 90)
        )
        for a in range(1, 8)
    ]
    cfg = DataConfig(split_fractions=(1.0, 0.0, 0.0))
    write_samples(build_tracks(agents), tmp_path / "s", cfg)
    ds = SampleDataset(tmp_path / "s")
    b = next(ds.batches("train", 4))
    out = run(tiny_params, b, jax.random.key(0))
    assert out.mu.shape == (4, 6, 25, 2)
    assert np.asarray(out.nbr_pred_mask).any()
    x = train_inputs(b)
    terms = losses.loss_terms(train_apply(tiny_params, x, jax.random.key(0)), x)
    assert all(np.isfinite(float(v)) for v in terms.values())


def test_constant_velocity_extrapolation():
    pos = jnp.stack([jnp.arange(6.0), jnp.zeros(6)], -1)  # 1 m per frame along x
    mask = jnp.array([False, True, True, True, True, False])  # last valid frame is 4
    cv = models.constant_velocity(pos * mask[:, None], mask, 3, 3)
    np.testing.assert_allclose(np.asarray(cv[:, 0]), [6.0, 7.0, 8.0])  # 4 + (1 + f)·1
    single = jnp.array([False] * 5 + [True])
    np.testing.assert_allclose(np.asarray(models.constant_velocity(pos, single, 2, 3)[:, 0]), 5.0)


def test_config_sections_and_overrides():
    cfg = override(
        Config(),
        [
            "model.encoder_dim=32",
            "diffusion.sampler_steps=null",
            "model.denoiser_hidden=[64,64]",
            "model.use_diffusion=false",
        ],
    )
    assert cfg.model.encoder_dim == 32 and cfg.diffusion.sampler_steps is None
    assert cfg.model.denoiser_hidden == (64, 64) and not cfg.model.use_diffusion
    assert ablation(Config(), "C").model.use_spatial_encoder is False
    with pytest.raises(Exception, match="unknown ablation"):
        ablation(Config(), "Z")
    hash(Config())  # static metadata of Params: must be hashable


def test_clip_x0_bounds_the_units(tiny_params, batch):
    """``diffusion.clip_x0``: DDIM's last step returns the clipped ``x̂_0``, so every unit lies
    within ``clip · scale_m`` metres of its neighbour's constant-velocity extrapolation; a clip
    that never binds changes nothing."""
    bound = 0.05

    def with_clip(c):
        cfg = dataclasses.replace(
            TINY, diffusion=dataclasses.replace(TINY.diffusion, clip_x0=c, sampler="ddim")
        )
        return dataclasses.replace(tiny_params, arch=models.Architecture.of(cfg))

    key = jax.random.key(0)
    plain = run(with_clip(None), batch, key)
    loose = run(with_clip(1e6), batch, key)
    tight = run(with_clip(bound), batch, key)
    chex.assert_trees_all_close(loose.nbr_units, plain.nbr_units, atol=1e-4)
    units = np.asarray(tight.nbr_units)  # [B, N, K, F, 2] metres
    centre = np.median(units, axis=2, keepdims=True)
    have = np.abs(units).sum(axis=(2, 3, 4)) > 0
    spread = np.abs(units - centre)[have]
    assert spread.max() <= 2 * bound * TINY.diffusion.scale_m + 1e-4
    assert (
        np.abs(
            np.asarray(plain.nbr_units) - np.median(np.asarray(plain.nbr_units), 2, keepdims=True)
        )[have].max()
        > spread.max()
    )


def test_timestep_spacing_reaches_the_sampler(tiny_params, batch):
    """The sampler's spacing picks the steps a strided DDIM visits (TINY: 2 of 10; trailing 9,
    4; leading 5, 0; linspace 9, 0): the config's default is trailing, and each spacing gives
    other units from one trained model; an unknown one is refused with its config key."""
    steps = TINY.diffusion.sampler_steps
    key = jax.random.key(0)
    units = {
        sp: run(tiny_params, batch, key, sampler=diffusion.DDIM(steps, spacing=sp)).nbr_units
        for sp in TIMESTEP_SPACINGS
    }
    default = models.default_sampler(TINY)
    assert TINY.diffusion.timestep_spacing == "trailing" == default.spacing
    chex.assert_trees_all_equal(
        run(tiny_params, batch, key, sampler=default).nbr_units, units["trailing"]
    )
    for a, b in [("trailing", "leading"), ("trailing", "linspace"), ("leading", "linspace")]:
        assert np.abs(np.asarray(units[a]) - np.asarray(units[b])).max() > 1e-3, (a, b)
    bad = dataclasses.replace(
        TINY, diffusion=dataclasses.replace(TINY.diffusion, timestep_spacing="uniform")
    )
    with pytest.raises(
        InputError, match="diffusion.sampler 'ddim': unknown timestep spacing 'uniform'"
    ):
        models.default_sampler(bad)


def test_prediction_reaches_the_loss_and_the_sampler(tiny_params, batch):
    """``diffusion.prediction`` sets the denoising loss's target and how the sampler reads the
    same network's output: ``x0`` and ``v`` give another loss and other units than ``eps``
    from the same parameters and key; an unknown kind is refused when the model is built."""

    def with_prediction(p):
        cfg = dataclasses.replace(TINY, diffusion=dataclasses.replace(TINY.diffusion, prediction=p))
        return dataclasses.replace(tiny_params, arch=models.Architecture.of(cfg))

    key = jax.random.key(0)
    # eps is TINY itself, so its loss and units reuse the compiles other tests share.
    assert TINY.diffusion.prediction == "eps"
    kinds = ("eps", "x0", "v")
    losses = {p: train_apply(with_prediction(p), train_inputs(batch), key).eps_loss for p in kinds}
    units = {p: run(with_prediction(p), batch, key).nbr_units for p in kinds}
    for p in ("x0", "v"):
        assert np.isfinite(float(losses[p]))
        assert abs(float(losses[p]) - float(losses["eps"])) > 1e-4, p
        assert np.abs(np.asarray(units[p]) - np.asarray(units["eps"])).max() > 1e-3, p
    bad = dataclasses.replace(TINY, diffusion=dataclasses.replace(TINY.diffusion, prediction="mu"))
    with pytest.raises(InputError, match="diffusion.prediction 'mu' is not one of"):
        models.init(jax.random.key(0), bad)


def test_gaussian_params_increments_sum_along_the_future():
    """``μ_t = base_t + (s / F) Σ_{τ ≤ t} z_τ`` with increments, ``base_t + s z_t`` without;
    the deviations and correlation do not depend on it."""
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(2, 3, 4, 5)).astype(np.float32)  # [batch, modes, F = 4, 5]
    base = rng.normal(size=(2, 1, 4, 2)).astype(np.float32)
    mu, sigma, rho = models.gaussian_params(jnp.asarray(raw), jnp.asarray(base), 10.0)
    mu_i, sigma_i, rho_i = models.gaussian_params(
        jnp.asarray(raw), jnp.asarray(base), 10.0, increments=True
    )
    chex.assert_trees_all_close(mu, base + 10.0 * raw[..., :2], rtol=1e-6, atol=1e-5)
    expected = base + 10.0 / 4 * np.cumsum(raw[..., :2].astype(np.float64), axis=-2)
    chex.assert_trees_all_close(mu_i, expected.astype(np.float32), rtol=1e-6, atol=1e-5)
    chex.assert_trees_all_close((sigma_i, rho_i), (sigma, rho), rtol=0, atol=0)
    # the first frame's offset is a 1/F share of the plain one: a residual grows from zero
    chex.assert_trees_all_close(
        mu_i[..., 0, :] - base[..., 0, :], (mu - base)[..., 0, :] / 4, rtol=1e-5, atol=1e-5
    )


def test_residual_increments_reach_the_network(tiny_params, batch):
    """The same weights under ``model.residual_increments``: the modes' means are the CV base
    plus the running sum of the plain network's offsets over ``F``; nothing else changes."""
    cfg = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, residual_increments=True))
    params = dataclasses.replace(tiny_params, arch=models.architecture(cfg))
    key = jax.random.key(3)
    plain, inc = run(tiny_params, batch, key), run(params, batch, key)
    mask = np.asarray(batch["hist_mask"], bool)
    hist = np.where(mask[..., None], batch["hist"], 0.0).astype(np.float32)
    base = np.asarray(
        models.constant_velocity(hist, mask, 25, TINY.model.cv_lookback_frames), np.float64
    )[:, None]
    offset = np.asarray(plain.mu, np.float64) - base
    expected = base + np.cumsum(offset, axis=-2) / offset.shape[-2]
    chex.assert_trees_all_close(np.asarray(inc.mu), expected.astype(np.float32), atol=1e-4)
    chex.assert_trees_all_close(
        (inc.sigma, inc.rho, inc.mode_log_probs, inc.nbr_pred),
        (plain.sigma, plain.rho, plain.mode_log_probs, plain.nbr_pred),
        rtol=1e-6,
        atol=1e-6,
    )


def test_omega_is_the_deepsets_map_of_its_docstring():
    """``Ŷ = ρ(mean_k φ(unit_k))`` with φ applied to every unit (float64 reference), though
    the module averages before φ's affine last layer; symmetric in the units."""
    from flax import nnx

    from cdstraj_jax.models.denoiser import Omega

    omega = Omega(5, 16, rngs=nnx.Rngs(params=0))
    units = jax.random.normal(jax.random.key(1), (3, 2, 7, 5, 2))  # [B, M, K, F, 2]
    p = {n: getattr(omega, n) for n in ("phi1", "phi2", "rho1", "rho2")}
    w = {
        n: (np.asarray(v.kernel.value, np.float64), np.asarray(v.bias.value, np.float64))
        for n, v in p.items()
    }
    silu = lambda a: a / (1.0 + np.exp(-a))  # noqa: E731
    lin = lambda n, a: a @ w[n][0] + w[n][1]  # noqa: E731
    x = np.asarray(units, np.float64).reshape(3, 2, 7, 10)
    phi = lin("phi2", silu(lin("phi1", x)))  # φ of every unit, [B, M, K, H]
    expected = lin("rho2", silu(lin("rho1", silu(phi.mean(axis=-2))))).reshape(3, 2, 5, 2)
    out = omega(units)
    chex.assert_trees_all_close(out, expected.astype(np.float32), rtol=1e-5, atol=1e-6)
    perm = jax.random.permutation(jax.random.key(2), 7)
    chex.assert_trees_all_close(omega(units[:, :, perm]), out, rtol=1e-5, atol=1e-6)
