"""Ensembles: stacking runs' parameters, the pooled mixture and the mean point (no training).

The trained-run tests (one vmapped prediction equals each member's own, the CLI) are in
``test_evaluation_run.py``, beside the run they share.
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cdstraj_jax.errors import InputError
from cdstraj_jax.evaluation import ensemble as ens
from cdstraj_jax.evaluation.evaluate import best_mode, mixture_mean, point_nll
from cdstraj_jax.models import cdstraj as model
from tests.helpers import TINY

E, B, M, F = 3, 4, 6, 5
HOW = model.default_sampling(TINY)


def _stacked_outputs(seed: int) -> model.Outputs:
    """Random member outputs ``[E, B, ...]`` with normalised mode and maneuver probabilities."""
    rng = np.random.default_rng(seed)
    lat = jax.nn.log_softmax(jnp.asarray(rng.normal(size=(E, B, 3)), jnp.float32))
    lon = jax.nn.log_softmax(jnp.asarray(rng.normal(size=(E, B, 2)), jnp.float32))
    modes = (lat[..., :, None] + lon[..., None, :]).reshape(E, B, M)  # lateral-major
    return model.Outputs(
        mode_log_probs=modes,
        lat_log_probs=lat,
        lon_log_probs=lon,
        mu=jnp.asarray(rng.normal(scale=3.0, size=(E, B, M, F, 2)), jnp.float32),
        sigma=jnp.asarray(rng.uniform(0.3, 2.0, size=(E, B, M, F, 2)), jnp.float32),
        rho=jnp.asarray(rng.uniform(-0.8, 0.8, size=(E, B, M, F)), jnp.float32),
    )


def test_pooled_mixture_is_the_mean_of_the_members_densities():
    out = _stacked_outputs(0)
    fut = jnp.asarray(np.random.default_rng(1).normal(scale=3.0, size=(B, F, 2)), jnp.float32)
    pooled = ens.pool(out)
    chex.assert_shape(pooled.mu, (B, E * M, F, 2))
    chex.assert_shape(pooled.mode_log_probs, (B, E * M))
    chex.assert_trees_all_close(jnp.exp(pooled.mode_log_probs).sum(-1), jnp.ones(B), atol=1e-5)
    # Member-major: pooled mode e·M + m is member e's mode m.
    chex.assert_trees_all_close(pooled.mu[:, M + 2], out.mu[1][:, 2])
    # p(y) = (1/E) Σ_e p_e(y), each p_e the member's own mixture, per window and step.
    member_nll = np.stack([np.asarray(point_nll(ens.member(out, e), fut)) for e in range(E)])
    want = -np.log(np.mean(np.exp(-member_nll.astype(np.float64)), axis=0))
    np.testing.assert_allclose(np.asarray(point_nll(pooled, fut)), want, rtol=1e-5, atol=1e-5)
    # The maneuver: the log of the members' mean class probabilities.
    chex.assert_trees_all_close(
        jnp.exp(pooled.lat_log_probs), jnp.exp(out.lat_log_probs).mean(0), atol=1e-6
    )
    assert pooled.nbr_pred is None and pooled.nbr_units is None


def test_mean_point_averages_the_members_points():
    out = _stacked_outputs(2)
    # The most probable mode: each member's own argmax, then their mean.
    want = np.mean([best_mode(ens.member(out, e)) for e in range(E)], axis=0)
    np.testing.assert_allclose(ens.mean_point(out, best_mode), want, atol=1e-6)
    # It is not the pooled mixture's most probable component, a single member's mode.
    assert not np.allclose(ens.mean_point(out, best_mode), best_mode(ens.pool(out)), atol=1e-3)
    # The mixture mean of the pooled mixture is the mean of the members' mixture means.
    np.testing.assert_allclose(
        ens.mean_point(out, mixture_mean), mixture_mean(ens.pool(out)), atol=1e-5
    )


def test_an_ensemble_of_one_model_repeated_is_that_model():
    one = ens.member(_stacked_outputs(3), 0)
    out = jax.tree.map(lambda x: jnp.stack([x, x]), one)
    fut = jnp.zeros((B, F, 2))
    np.testing.assert_allclose(ens.mean_point(out, best_mode), best_mode(one), atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(point_nll(ens.pool(out), fut)), np.asarray(point_nll(one, fut)), atol=1e-5
    )


def test_stack_puts_the_members_on_a_leading_axis():
    a = model.init(jax.random.key(0), TINY)
    b = model.init(jax.random.key(1), TINY)
    e = ens.stack([a, b], ["runs/a", "runs/b"])
    assert e.size == 2 and e.runs == ("runs/a", "runs/b") and e.arch == model.Architecture.of(TINY)
    for x, y, s in zip(
        jax.tree.leaves(a.state),
        jax.tree.leaves(b.state),
        jax.tree.leaves(e.params.state),
        strict=True,
    ):
        assert s.shape == (2, *x.shape)
        np.testing.assert_array_equal(s[0], x)
        np.testing.assert_array_equal(s[1], y)
    # Members may differ in training and sampling: their parameters carry only the
    # architecture, so a changed seed or schedule stacks as it is, with no stripping.
    other = dataclasses.replace(
        TINY,
        train=dataclasses.replace(TINY.train, seed=7),
        diffusion=dataclasses.replace(TINY.diffusion, schedule="cosine", sampler="ddpm"),
    )
    c = model.init(jax.random.key(7), other)
    assert c.arch == a.arch
    assert ens.stack([c, a], ["runs/c", "runs/a"]).arch == a.arch


def test_stack_refuses_another_architecture_or_a_single_run():
    a = model.init(jax.random.key(0), TINY)
    wider = dataclasses.replace(TINY, model=dataclasses.replace(TINY.model, decoder_dim=24))
    b = model.Params(state=a.state, arch=model.Architecture.of(wider))  # refused before stacking
    with pytest.raises(InputError) as e:
        ens.stack([a, b], ["runs/a", "runs/wide"])
    msg = str(e.value)
    assert msg.startswith("runs/wide: model.decoder_dim = 24") and "runs/a" in msg
    assert "\n" not in msg
    with pytest.raises(InputError, match="two runs or more"):
        ens.stack([a], ["runs/a"])


def test_both_strategies_predict_the_same_and_a_third_is_refused():
    from tests.helpers import assert_outputs_close, synthetic_batch

    members = [model.init(jax.random.key(s), TINY) for s in (0, 1)]
    e = ens.stack(members, ["runs/a", "runs/b"])
    batch, key = synthetic_batch(3), jax.random.key(5)
    mapped = ens.predict_members(e, batch, key, strategy="map", return_units=True, **HOW)
    vmapped = ens.predict_members(e, batch, key, strategy="vmap", return_units=True, **HOW)
    assert_outputs_close(mapped, vmapped, atol=1e-5, rtol=1e-4)
    alone = model.predict(members[1], batch, key, **HOW)
    np.testing.assert_allclose(mapped.mu[1], alone.mu, atol=1e-5, rtol=1e-4)
    assert ens.default_strategy() == ("map" if jax.default_backend() == "cpu" else "vmap")
    with pytest.raises(ValueError, match="strategy 'pmap': one of vmap, map"):
        ens.predict_members(e, batch, key, strategy="pmap", **HOW)
