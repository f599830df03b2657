"""The train step's hyperparameters are traced: its learning rate is optax's schedule, and other
numbers reuse one trace."""

from __future__ import annotations

import dataclasses
import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cdstraj_jax.config import override
from cdstraj_jax.data.dataset import SampleDataset, write_samples
from cdstraj_jax.training import step as train_step
from cdstraj_jax.training.feed import device_batch, train_batch
from cdstraj_jax.training.state import init_state
from tests.conftest import tiny_tracks
from tests.helpers import CFG, DATA_CFG


@pytest.mark.parametrize(
    ("total", "warmup", "fraction"), [(1, 100, 0.05), (2, 0, 0.0), (40, 2, 0.05), (1000, 100, 0.3)]
)
def test_the_learning_rate_is_optax_warmup_cosine_decay(total, warmup, fraction):
    tc = dataclasses.replace(CFG.train, warmup_steps=warmup, final_lr_fraction=fraction)
    hp = train_step.hyperparams(dataclasses.replace(CFG, train=tc), total)
    want = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=tc.learning_rate,
        warmup_steps=min(warmup, max(total - 1, 0)),
        decay_steps=max(total, 1),
        end_value=tc.learning_rate * fraction,
    )
    counts = jnp.arange(total + 3, dtype=jnp.int32)
    got = jax.jit(jax.vmap(train_step.learning_rate_at, (None, 0)))(hp, counts)
    chex.assert_trees_all_close(got, jax.vmap(want)(counts), atol=1e-10, rtol=2e-6)


def test_a_constant_rate_is_the_peak():
    cfg = override(CFG, ["train.lr_schedule=constant", "train.learning_rate=0.02"])
    hp = train_step.hyperparams(cfg, 10)
    assert float(train_step.learning_rate_at(hp, jnp.int32(7))) == np.float32(0.02)


@pytest.mark.parametrize("kind", ["cosine", "constant"])
def test_the_optimizer_state_has_the_layout_of_optax_at_python_numbers(kind):
    """So checkpoints written when the optimizer closed over the config's numbers restore."""
    cfg = override(CFG, [f"train.lr_schedule={kind}"])
    tc = cfg.train
    lr = tc.learning_rate
    if kind == "cosine":
        lr = optax.warmup_cosine_decay_schedule(0.0, lr, 2, 10, lr * tc.final_lr_fraction)
    plain = optax.chain(
        optax.clip_by_global_norm(tc.grad_clip_norm),
        optax.adamw(lr, weight_decay=tc.weight_decay),
    )
    params = {"w": jnp.ones(3), "b": jnp.zeros(())}
    have = train_step.make_optimizer(cfg, 10).init(params)
    assert jax.tree.structure(have) == jax.tree.structure(plain.init(params))


def test_the_numbers_are_leaves_and_the_structure_is_static():
    hp = train_step.hyperparams(CFG, 100)
    leaves, treedef = jax.tree.flatten(hp)
    other = train_step.hyperparams(
        override(CFG, ["train.seed=5", "train.learning_rate=0.1", "diffusion.beta_end=0.02"]), 7
    )
    assert jax.tree.structure(other) == treedef
    assert len(leaves) >= 10 + len(jax.tree.leaves(hp.schedule))
    assert jax.tree.structure(
        train_step.hyperparams(override(CFG, ["train.ema_decay=0.9"]), 7)
    ) != (treedef)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    d = tmp_path_factory.mktemp("data") / "samples"
    write_samples(tiny_tracks(), d, DATA_CFG)
    _, b = next(itertools.islice(train_batch(SampleDataset(d), CFG, 0), 1))
    return device_batch(b, None)


def test_other_numbers_reuse_the_trace_and_change_the_step(batch):
    """A step under another learning rate, loss weight, clip norm, seed and diffusion schedule
    runs the same trace, and its numbers do reach the update."""
    fn = train_step.train_step("mse")
    devices = tuple(jax.devices()[:1])  # placed as the training loop places them: one compile
    state = train_step.place(init_state(CFG, train_step.make_optimizer(CFG, 10)), devices)
    key = jax.random.key(0)
    hp = train_step.place(train_step.hyperparams(CFG, 10), devices)
    copy = jax.tree.map(jnp.copy, state)
    first, metrics = fn(copy, batch, key, hp)
    traces = train_step.TRACE_COUNTS["train_step"]
    other = train_step.hyperparams(
        override(
            CFG,
            [
                "train.learning_rate=0.01",
                "train.warmup_steps=0",
                "train.traj_weight=2.0",
                "train.grad_clip_norm=0.3",
                "diffusion.beta_end=0.03",
            ],
        ),
        10,
    )
    other = train_step.place(other, devices)
    second, metrics2 = fn(jax.tree.map(jnp.copy, state), batch, key, other)
    assert train_step.TRACE_COUNTS["train_step"] == traces
    assert bool(metrics["finite"]) and bool(metrics2["finite"])
    assert float(metrics2["loss"]) != float(metrics["loss"])  # twice the trajectory weight
    gap = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), first.params, second.params)
    assert max(jax.tree.leaves(gap)) > 1e-4
