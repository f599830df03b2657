"""Checkpoints with orbax: the last few, and the best on validation, in one work directory.

Two ``orbax.checkpoint.CheckpointManager`` s share the layout ``WORKDIR/checkpoints/last`` (the
newest ``max_to_keep`` steps) and ``WORKDIR/checkpoints/best`` (the single best step by the
validation metric, lower is better). Each checkpoint holds the state's arrays (``state``) and a
JSON dict (``meta``: the data position, the config hash, parameter shapes). Orbax writes every
checkpoint to a temporary directory and renames it when complete, so an interrupted save never
replaces a good checkpoint.

The arrays are stored packed (``meta["layout"] == "packed"``): the state's leaves, in PyTree
order, raveled and concatenated into one 1-D array per dtype (:func:`pack`), and restored by
splitting those along the target's structure (:func:`unpack`). A train state is a few hundred
small arrays, and orbax's cost is per array: packed, a save takes 0.03-0.06 s and a restore
0.01-0.05 s where leaf by leaf they took 0.6-0.9 s and 0.4-0.7 s (the tiny test model's 315
leaves, one process on 2 cores). A checkpoint without ``layout`` (written leaf by leaf) still
restores.

In a multi-process run (:mod:`cdstraj_jax.training.distributed`) every process opens the same
directory (a file system they all see) and makes every call, in the same order with the same
step and state: orbax writes each array's shards once, from the processes that hold them, and
the JSON metadata from process 0 alone (so its ``train_s`` is process 0's wall time), and it
synchronises the processes around every save and deletion. Every decision here (skip a second
save of a step, keep a new best) reads the stored metadata, which every process reads alike.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from cdstraj_jax.errors import InputError

CHECKPOINT_KINDS = ("best", "last")
"""The ``which`` of :meth:`Checkpointer.restore`: the best on validation, or the latest."""


def _without_time(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k != "train_s"}


def tree_shapes(tree) -> dict[str, list[int]]:
    """``{"path/to/leaf": shape}`` of a PyTree (for comparing model shapes before restoring)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): list(np.shape(x)) for p, x in flat}


LAYOUT = "packed"
"""``meta["layout"]`` of a checkpoint whose arrays are :func:`pack` ed."""


def _host(x) -> np.ndarray:
    """A leaf's value on this host: a replicated array's local copy (in a multi-process run
    no process can read the global array whole)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if not x.sharding.is_fully_replicated:
            raise ValueError(f"cannot pack an array sharded as {x.sharding}: states are replicated")
        return np.asarray(x.addressable_data(0))
    return np.asarray(x)


def pack(tree) -> dict[str, np.ndarray]:
    """The leaves of ``tree`` in PyTree order, raveled and concatenated by dtype.

    Returns:
        ``{dtype name: [n]}``, ``n`` the dtype's leaves' total size.
    """
    groups: dict[str, list[np.ndarray]] = {}
    for x in jax.tree.leaves(tree):
        host = _host(x)
        groups.setdefault(host.dtype.name, []).append(host.ravel())
    return {name: np.concatenate(parts) for name, parts in groups.items()}


def packed_structs(tree) -> dict[str, jax.ShapeDtypeStruct]:
    """The shapes and dtypes :func:`pack` gives ``tree`` (arrays or shape structs)."""
    sizes: dict[str, int] = {}
    for x in jax.tree.leaves(tree):
        name = np.dtype(x.dtype).name
        sizes[name] = sizes.get(name, 0) + int(np.prod(x.shape, dtype=np.int64))
    return {name: jax.ShapeDtypeStruct((n,), np.dtype(name)) for name, n in sizes.items()}


def unpack(packed: dict, target):
    """The inverse of :func:`pack`: ``target``'s structure (arrays or shape structs) filled
    from ``packed``, each leaf placed with the target leaf's sharding where it has one.

    Raises:
        ValueError: ``packed`` holds other dtypes or sizes than ``target`` needs.
    """
    leaves, treedef = jax.tree.flatten(target)
    # sliced on the host: one transfer per dtype, not a device op per leaf
    packed = {name: np.asarray(v) for name, v in packed.items()}
    offsets = dict.fromkeys(packed, 0)
    out = []
    for t in leaves:
        name, size = np.dtype(t.dtype).name, int(np.prod(t.shape, dtype=np.int64))
        if name not in packed:
            raise ValueError(f"no {name} arrays stored (stored: {sorted(packed)})")
        start = offsets[name]
        value = packed[name][start : start + size]
        if value.size != size:
            raise ValueError(f"{packed[name].size} {name} values stored, the target needs more")
        offsets[name] = start + size
        value = value.reshape(t.shape)
        sharding = getattr(t, "sharding", None)
        if sharding is None:
            out.append(jax.device_put(value))
        else:
            out.append(jax.make_array_from_callback(value.shape, sharding, lambda i, v=value: v[i]))
    for name, used in offsets.items():
        if packed[name].size != used:
            raise ValueError(f"{packed[name].size} {name} values stored, the target needs {used}")
    return treedef.unflatten(out)


def _stored(state):
    """What is written for ``state``: a dataclass state as the dict of its fields that are not
    None, so that an optional field (``TrainState.ema``) leaves the layout of the checkpoints
    without it as it was, and they still restore."""
    if dataclasses.is_dataclass(state) and not isinstance(state, type):
        values = {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
        return {k: v for k, v in values.items() if v is not None}
    return state


class Checkpointer:
    """Saves and restores ``(state, meta)`` pairs.

    Args:
        workdir: the run's work directory.
        max_to_keep: how many of the newest checkpoints to keep.
    """

    def __init__(self, workdir: str | os.PathLike, *, max_to_keep: int = 3):
        root = Path(workdir).absolute() / "checkpoints"
        self.last = ocp.CheckpointManager(
            root / "last",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False
            ),
        )
        self.best = ocp.CheckpointManager(
            root / "best",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1,
                create=True,
                best_fn=lambda m: m["best_value"],
                best_mode="min",
                enable_async_checkpointing=False,
            ),
        )

    @staticmethod
    def _args(state, meta):
        return ocp.args.Composite(
            state=ocp.args.StandardSave(pack(_stored(state))), meta=ocp.args.JsonSave(meta)
        )

    def save(self, step: int, state, meta: dict) -> None:
        """Saves ``state`` (arrays only) and ``meta`` as the newest checkpoint at ``step``.

        A second save at the newest checkpoint's step (the epoch-end save after the
        validation, where a periodic or interrupt save of the same step holds the position and
        patience count from before it) replaces that checkpoint's metadata; the arrays are the
        same step's. It is skipped when nothing but the wall time ``train_s`` would change.
        """
        meta = {**meta, "shapes": tree_shapes(state), "layout": LAYOUT}
        if self.last.latest_step() == step:
            old = self.read_meta(step)
            if _without_time(old) == _without_time(meta):
                return
            # The older kept checkpoints stay, so a failure between these two calls leaves a
            # consistent (earlier) point to resume from.
            self.last.delete(step)
        self.last.save(step, args=self._args(state, meta))
        self.last.wait_until_finished()

    def save_best(self, step: int, state, meta: dict, value: float, metric: str = "") -> bool:
        """Offers ``state`` as the best checkpoint; keeps it only if ``value`` (of the validation
        metric named ``metric``, lower is better) is the lowest so far."""
        best = self.best_value()
        if best is not None and not value < best:
            return False
        meta = {
            **meta,
            "shapes": tree_shapes(state),
            "layout": LAYOUT,
            "best_metric": metric,
            "best_value": float(value),
        }
        self.best.save(
            step, args=self._args(state, meta), metrics={"best_value": float(value)}, force=True
        )
        self.best.wait_until_finished()
        return True

    def best_value(self) -> float | None:
        step = self.best.best_step()
        if step is None:
            return None
        return float(self.read_meta(step, which="best")["best_value"])

    def latest_step(self, which: str = "last") -> int | None:
        return self._manager(which).latest_step()

    def _manager(self, which):
        if which not in CHECKPOINT_KINDS:
            raise ValueError(which)
        return self.last if which == "last" else self.best

    def read_meta(self, step: int | None = None, *, which: str = "last") -> dict:
        mgr = self._manager(which)
        step = mgr.latest_step() if step is None else step
        if which == "best" and step is None:
            step = mgr.best_step()
        restored = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(restored["meta"])

    def restore(self, target, step: int | None = None, *, which: str = "last"):
        """Restores ``(state, meta)`` into the structure of ``target`` (arrays or shape structs).

        Raises:
            InputError: no checkpoint, or its shapes differ from ``target``'s (another model).
        """
        mgr = self._manager(which)
        step = (mgr.best_step() if which == "best" else mgr.latest_step()) if step is None else step
        if step is None:
            raise InputError(mgr.directory, "no checkpoint to restore")
        meta = self.read_meta(step, which=which)
        want = tree_shapes(target)
        have = meta.get("shapes", {})
        for k, shape in want.items():
            if k not in have:
                raise InputError(
                    mgr.directory / str(step),
                    f"checkpoint has no parameter '{k}' (from another model?)",
                )
            if list(have[k]) != list(shape):
                raise InputError(
                    mgr.directory / str(step),
                    f"parameter '{k}': checkpoint shape {have[k]}, model shape {shape}",
                )
        extra = sorted(set(have) - set(want))
        if extra:
            raise InputError(
                mgr.directory / str(step),
                f"checkpoint has parameters the model lacks, e.g. '{extra[0]}'",
            )
        stored = _stored(target)
        is_packed = meta.get("layout") == LAYOUT
        if is_packed:
            abstract = packed_structs(stored)
        else:  # written leaf by leaf
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, stored)
        restored = mgr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        state = restored["state"]
        if is_packed:
            try:
                state = unpack(state, stored)
            except ValueError as e:
                raise InputError(mgr.directory / str(step), f"checkpoint arrays: {e}") from None
        if stored is not target:  # a dataclass state, restored field by field
            state = dataclasses.replace(target, **state)
        return state, dict(restored["meta"])

    def close(self):
        self.last.close()
        self.best.close()
