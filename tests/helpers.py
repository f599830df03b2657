"""What several test files share: tiny configs and batches, oracles, benchmark scripts.

Not a test module (pytest collects none of it), so a test file imports these from here and
never from another test file; the fixtures and the synthetic-scene builders are in
``conftest.py``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
import types

import jax.numpy as jnp
import numpy as np

from cdstraj_jax import models
from cdstraj_jax.config import Config, DataConfig, DiffusionConfig, ModelConfig, TrainConfig
from cdstraj_jax.models import cdstraj as cdstraj_module
from tests.conftest import REPO

# --------------------------------------------------------------------------------------------
# A tiny model: its config, a random batch, what its training step reads.
# --------------------------------------------------------------------------------------------

TINY = Config(
    model=ModelConfig(
        embed_dim=8,
        encoder_dim=16,
        num_heads=2,
        head_dim=8,
        decoder_dim=16,
        context_dim=16,
        context_layers=1,
        context_heads=2,
        context_ffn_dim=32,
        denoiser_hidden=(32, 32),
        time_embed_dim=8,
        omega_dim=16,
        max_neighbours=8,
    ),
    diffusion=DiffusionConfig(
        num_steps=10, max_neighbours=4, num_units=3, train_units=2, sampler_steps=2
    ),
)


def synthetic_batch(b=4, *, n=39, h=16, f=25, occupied=5, seed=0):
    """A random batch in the format of ``SampleDataset.batches``: straight-ish vehicles in
    three lanes, neighbours in random slots with unique ids, some with late-starting histories
    and early-ending futures."""
    rng = np.random.default_rng(seed)
    t = np.arange(-h + 1, f + 1) * 0.2
    keys = (
        "hist",
        "hist_mask",
        "fut",
        "fut_mask",
        "nbr_id",
        "nbr_hist",
        "nbr_hist_mask",
        "nbr_fut",
        "nbr_fut_mask",
        "lat_maneuver",
        "lon_maneuver",
    )
    out = {k: [] for k in keys}
    for _ in range(b):
        v, lat = rng.uniform(5, 15), rng.normal() * 0.3
        traj = np.stack([v * t, lat * t + 0.05 * rng.normal() * t**2], -1).astype(np.float32)
        traj -= traj[h - 1]
        fm = np.ones(f, bool)
        fm[rng.integers(10, f + 1) :] = False
        ids = -np.ones(n, np.int64)
        nh, nf = np.zeros((n, h, 2), np.float32), np.zeros((n, f, 2), np.float32)
        nhm, nfm = np.zeros((n, h), bool), np.zeros((n, f), bool)
        for s, slot in enumerate(rng.choice(n, occupied, replace=False)):
            ids[slot] = 100 + s
            x0, y0 = rng.uniform(-30, 30), rng.choice([-3.7, 0.0, 3.7]) + 0.3 * rng.normal()
            vv = rng.uniform(5, 15) - v
            tr = np.stack([x0 + vv * t, y0 + 0.1 * rng.normal() * t], -1)
            start, stop = rng.integers(0, 6), rng.integers(5, f + 1)
            nh[slot, start:], nhm[slot, start:] = tr[:h][start:], True
            nf[slot, :stop], nfm[slot, :stop] = tr[h:][:stop], True
        vals = (
            traj[:h],
            np.ones(h, bool),
            traj[h:],
            fm,
            ids,
            nh,
            nhm,
            nf,
            nfm,
            np.int8(rng.integers(0, 3)),
            np.int8(rng.integers(0, 2)),
        )
        for k, val in zip(keys, vals, strict=True):
            out[k].append(val)
    batch = {k: np.stack(v) for k, v in out.items()}
    batch["sample_mask"] = np.ones(b, bool)
    return batch


def train_inputs(batch):
    """Everything ``apply(train=True)`` and the losses read, as JAX arrays."""
    arrays = models.model_inputs(batch, train=True)
    arrays.update({k: jnp.asarray(batch[k]) for k in cdstraj_module.LOSS_KEYS})
    return arrays


def assert_outputs_close(a, b, atol=1e-5, rtol=1e-5, fields=None):
    """Every field of two ``Outputs`` (or ``fields`` of them) equal to tolerance; ``None``
    where the other is ``None``."""
    for name in fields or [f.name for f in dataclasses.fields(a)]:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_allclose(
                np.asarray(x), np.asarray(y), atol=atol, rtol=rtol, err_msg=name
            )


# A tiny training run: the tiny model on the synthetic scenes of ``conftest.tiny_tracks``.
DATA_CFG = DataConfig(t0_stride=4, split_fractions=(0.6, 0.2, 0.2))
CFG = dataclasses.replace(
    TINY,
    name="tiny",
    data=DATA_CFG,
    train=TrainConfig(
        batch_size=16,
        eval_batch_size=32,
        mse_epochs=1,
        nll_epochs=1,
        warmup_steps=2,
        log_every_steps=1,
        checkpoint_every_steps=10_000,
        val_num_units=2,
        mirror_prob=0.5,
    ),
)


# The tiny model as ``--set`` overrides of the results scripts.
TINY_MODEL_SETS = [
    "model.embed_dim=8",
    "model.encoder_dim=16",
    "model.num_heads=2",
    "model.head_dim=8",
    "model.decoder_dim=16",
    "model.context_dim=16",
    "model.context_layers=1",
    "model.context_ffn_dim=32",
    "model.denoiser_hidden=[32]",
    "model.omega_dim=16",
    "diffusion.max_neighbours=4",
    "diffusion.train_units=2",
    "diffusion.num_units=4",
    "diffusion.sampler_steps=3",
]
# With a sparse windowing and one epoch a stage: the whole pipeline in about a minute on 2 cores.
TINY_SETS = [
    "data.t0_stride=20",
    "data.eval_t0_stride=10",
    "train.mse_epochs=1",
    "train.nll_epochs=1",
    *TINY_MODEL_SETS,
    "train.val_num_units=2",
    "train.tensorboard=false",
]


# --------------------------------------------------------------------------------------------
# Closed-form denoisers of Gaussian data.
# --------------------------------------------------------------------------------------------


def gaussian_eps(schedule, mu, s):
    """The optimal ε for x_0 ~ N(mu, s²): E[ε | x_t] = √(1−ᾱ_t)(x_t − √ᾱ_t μ)/(ᾱ_t s² + 1 − ᾱ_t).

    (x_t = √ᾱ x_0 + √(1−ᾱ) ε is jointly Gaussian with ε: Cov(ε, x_t) = √(1−ᾱ),
    Var(x_t) = ᾱ s² + 1 − ᾱ.) ``t`` is a scalar or one step per leading axis of ``x``.
    """

    def eps_fn(x, t, context):
        ab = schedule.alpha_bars[t].reshape(t.shape + (1,) * (x.ndim - t.ndim))
        return (x - jnp.sqrt(ab) * mu) * jnp.sqrt(1 - ab) / (ab * s**2 + 1 - ab)

    return eps_fn


def gaussian_oracle(schedule, mu, s, prediction):
    """The Bayes-optimal output E[y | x_t] of each parametrization, for x_0 ~ N(mu, s²).

    y is linear in (x_0, ε) and x_t fixes one combination of them, so E[y | x_t] is the same
    combination of E[x_0 | x_t] and E[ε | x_t].
    """
    eps_fn = gaussian_eps(schedule, mu, s)

    def fn(x, t, context):
        ab = schedule.alpha_bars[t].reshape(t.shape + (1,) * (x.ndim - t.ndim))
        eps = eps_fn(x, t, context)
        x0 = (x - jnp.sqrt(1 - ab) * eps) / jnp.sqrt(ab)
        return {"eps": eps, "x0": x0, "v": jnp.sqrt(ab) * eps - jnp.sqrt(1 - ab) * x0}[prediction]

    return fn


# --------------------------------------------------------------------------------------------
# Benchmark scripts.
# --------------------------------------------------------------------------------------------

BENCHMARKS = REPO / "benchmarks"


def load_script(name: str) -> types.ModuleType:
    """``benchmarks/<name>.py`` as a module, loaded from its file, ``sys.path`` untouched.

    The scripts are not a package; this is the one place tests load them. The module is
    registered in ``sys.modules`` as ``name``, so a second call returns it, and a script that
    imports a sibling by name (``compile_time.main``: ``from train_step import ...``) finds
    the sibling once it is loaded here.

    Args:
        name: the script's file name without ``.py``.

    Raises:
        FileNotFoundError: no such script.
    """
    path = BENCHMARKS / f"{name}.py"
    loaded = sys.modules.get(name)
    if loaded is not None and getattr(loaded, "__file__", None) == str(path):
        return loaded
    if not path.is_file():
        raise FileNotFoundError(path)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module
