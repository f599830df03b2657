"""orbax checkpoints: last-k and best kept, shape mismatch refused, nothing overwritten."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdstraj_jax.errors import InputError
from cdstraj_jax.training.checkpoint import Checkpointer, pack, unpack

DTYPES = (np.float32, np.int32, np.uint32, np.bool_)


def state(v, shape=(3,)):
    return {"params": {"w": jnp.full(shape, v), "b": jnp.zeros(2)}, "step": jnp.asarray(int(v))}


def test_keeps_last_k_and_best(tmp_path):
    ck = Checkpointer(tmp_path, max_to_keep=2)
    for step, val in [(1, 5.0), (2, 3.0), (3, 4.0), (4, 6.0)]:
        ck.save(step, state(step), {"epoch": step})
        ck.save_best(step, state(step), {"epoch": step}, val)
    assert ck.last.all_steps() == [3, 4]
    restored, meta = ck.restore(state(0))
    np.testing.assert_array_equal(restored["params"]["w"], 4.0)
    assert meta["epoch"] == 4
    best, meta = ck.restore(state(0), which="best")
    np.testing.assert_array_equal(best["params"]["w"], 2.0)
    assert meta["best_value"] == 3.0 and ck.best_value() == 3.0
    ck.close()
    # A new Checkpointer on the same workdir sees the same checkpoints.
    again = Checkpointer(tmp_path, max_to_keep=2)
    assert again.latest_step() == 4 and again.best_value() == 3.0
    again.close()


def test_shape_mismatch_is_a_clear_error(tmp_path):
    ck = Checkpointer(tmp_path)
    ck.save(1, state(1.0), {})
    with pytest.raises(
        InputError,
        match=r"parameter '\['params'\]\['w'\]': checkpoint shape \[3\], model shape \[4\]",
    ):
        ck.restore(state(0.0, shape=(4,)))
    with pytest.raises(InputError, match="no checkpoint"):
        Checkpointer(tmp_path / "other").restore(state(0.0))
    ck.close()


@settings(max_examples=30, deadline=None)
@given(
    shapes=st.lists(
        st.tuples(st.lists(st.integers(0, 4), max_size=3), st.sampled_from(DTYPES)),
        min_size=1,
        max_size=6,
    ),
    seed=st.integers(0, 2**16),
)
def test_pack_then_unpack_is_the_identity(shapes, seed):
    rng = np.random.default_rng(seed)
    tree = {
        f"leaf{i}": (rng.normal(size=shape) * 100).astype(dtype)
        for i, (shape, dtype) in enumerate(shapes)
    }
    packed = pack(tree)
    assert all(v.ndim == 1 for v in packed.values())
    assert {np.dtype(d).name for _, d in shapes} == set(packed)
    back = unpack(packed, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree))
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    for k in tree:
        assert back[k].dtype == tree[k].dtype
        np.testing.assert_array_equal(np.asarray(back[k]), tree[k])


def test_unpack_refuses_what_the_target_cannot_hold():
    tree = {"a": np.ones((2, 3), np.float32), "n": np.arange(4, dtype=np.int32)}
    packed = pack(tree)
    with pytest.raises(ValueError, match="no int32 arrays stored"):
        unpack({"float32": packed["float32"]}, tree)
    with pytest.raises(ValueError, match="5 float32 values stored, the target needs more"):
        unpack({**packed, "float32": packed["float32"][:5]}, tree)
    with pytest.raises(ValueError, match="7 float32 values stored, the target needs 6"):
        unpack({**packed, "float32": np.ones(7, np.float32)}, tree)


def test_a_checkpoint_packed_for_another_dtype_is_one_line(tmp_path):
    ck = Checkpointer(tmp_path)
    ck.save(1, state(1.0), {})
    target = state(0.0)
    target["params"]["b"] = jnp.zeros(2, jnp.int32)  # same shapes, another dtype
    msg = "checkpoint arrays: 1 int32 values stored, the target needs more"
    with pytest.raises(InputError, match=msg):
        ck.restore(target)
    ck.close()
