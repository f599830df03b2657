"""benchmarks/compile_time.py: each piece of the train step compiled on its own."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tests.conftest import REPO
from tests.helpers import load_script

compile_time = load_script("compile_time")
train_step = load_script("train_step")  # what compile_time.main imports by name


def test_hlo_counts_counts_instructions_and_while_loops():
    def two_loops(x):
        x = jax.lax.fori_loop(0, 3, lambda i, v: v * 2.0, x)
        return jax.lax.fori_loop(0, 4, lambda i, v: v + 1.0, x)

    x = jnp.ones(3)
    n, whiles = compile_time.hlo_counts(jax.jit(two_loops).lower(x).compile())
    assert whiles == 2 and n > 2
    n1, whiles1 = compile_time.hlo_counts(jax.jit(lambda v: v + 1.0).lower(x).compile())
    assert whiles1 == 0 and n1 < n


def test_benchmark_batches_come_from_a_config_with_its_own_split_list():
    # configs/ngsim.py lists the US-101 scenes by name; the benchmarks window the bundled SUMO
    # scenes, which that list does not name, and used to stop with "not assigned".
    from cdstraj_jax.config import load_config

    cfg = load_config(str(REPO / "configs" / "ngsim.py"), [])
    assert cfg.data.split_scenes is not None
    with train_step.bundled_samples(cfg) as ds:
        assert ds.num_samples("train") > 0
        batch = next(ds.batches("train", 4, seed=0))
    assert batch["hist"].shape[0] == 4 and batch["hist"].shape[-2:] == (cfg.data.hist_len, 2)
