"""The training loop: one jitted, donated, data-parallel train step per stage; orbax checkpoints.

Two stages, as the paper trains (after CS-LSTM): ``train.mse_epochs`` epochs of MSE on the
target's future, then ``train.nll_epochs`` epochs of the bivariate-Gaussian NLL; the maneuver
cross-entropy and the diffusion ε-loss are added in both, each weighted in the config.

Everything that decides a run's outcome is a pure function of the config: the batch order of
epoch ``e`` is ``SampleDataset.batches(seed=train.seed, epoch=e)``, the key of step ``s`` is
``fold_in(key(train.seed), s)``, and the mirror augmentation of batch ``b`` of epoch ``e`` is
drawn from ``default_rng([seed, e, b])``. So a run that is interrupted and resumed from a
checkpoint (which stores the step and the position in the data) ends with exactly the
parameters of an uninterrupted run.

Several processes (hosts, :mod:`cdstraj_jax.training.distributed`) train as one: the mesh spans
every process's devices, process ``p`` reads only reader ``p``'s part of each global batch
(``SampleDataset.batches(num_readers=P, reader_index=p)``) and feeds its own devices with it,
and a ``P``-process run visits the same global batches, and ends with the same parameters, as
a one-process run with ``train.data_readers=P``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil
import signal
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from cdstraj_jax.config import Config, DataConfig, config_diff, to_dict
from cdstraj_jax.config_rules import validate as validate_config
from cdstraj_jax.data.augment import mirror_batch
from cdstraj_jax.data.dataset import MANIFEST, SampleDataset
from cdstraj_jax.data.loader import Prefetch
from cdstraj_jax.errors import InputError, TrainingDiverged
from cdstraj_jax.evaluation.evaluate import evaluate_params
from cdstraj_jax.io import LOCK_NAME, directory_lock, write_json
from cdstraj_jax.models import cdstraj as model
from cdstraj_jax.training import distributed, losses
from cdstraj_jax.training.checkpoint import CHECKPOINT_KINDS, Checkpointer

STAGES = ("mse", "nll")
TRACE_COUNTS = {"train_step": 0}


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["step", "params", "opt_state", "ema"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class TrainState:
    """The whole training state (a PyTree).

    Attributes:
        step: ``[]`` int32, optimizer steps taken.
        params: the model's :class:`~cdstraj_jax.models.cdstraj.Params`, as the optimizer
            moves them.
        opt_state: optax state.
        ema: the exponential moving average of ``params`` (:func:`ema_update`) when
            ``train.ema_decay`` is set, else None (no leaves, so checkpoints of runs without
            it keep their layout).
    """

    step: jax.Array
    params: model.Params
    opt_state: optax.OptState
    ema: model.Params | None = None

    @property
    def eval_params(self) -> model.Params:
        """The parameters that are validated, kept as the best and evaluated: the average when
        there is one."""
        return self.params if self.ema is None else self.ema


def ema_decay_at(decay: float, step: jax.Array) -> jax.Array:
    """The averaging weight of step ``step`` (the count of updates so far, from 0):
    ``min(decay, (1 + step) / (10 + step))``.

    The warm-up is ``tf.train.ExponentialMovingAverage``'s ``num_updates`` rule (the DDPM
    code's): with a constant ``decay`` the average of a short run would stay close to the
    initial parameters (at 0.999 it weighs them ``0.999**1608 ≈ 20 %`` after 1,608 steps).
    """
    step = jnp.asarray(step, jnp.float32)
    return jnp.minimum(decay, (1.0 + step) / (10.0 + step))


def ema_update(ema: model.Params, params: model.Params, decay: jax.Array) -> model.Params:
    """``ema ← decay · ema + (1 − decay) · params`` (Polyak averaging, as score_sde keeps its
    ``params_ema``), with ``optax.incremental_update``."""
    state = optax.incremental_update(params.state, ema.state, step_size=1.0 - decay)
    return dataclasses.replace(ema, state=state)


def make_optimizer(cfg: Config, total_steps: int) -> optax.GradientTransformation:
    """AdamW behind global-norm clipping, with warmup + cosine decay (or a constant rate)."""
    tc = cfg.train
    if tc.lr_schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            init_value=0.0,
            peak_value=tc.learning_rate,
            warmup_steps=min(tc.warmup_steps, max(total_steps - 1, 0)),
            decay_steps=max(total_steps, 1),
            end_value=tc.learning_rate * tc.final_lr_fraction,
        )
    elif tc.lr_schedule == "constant":
        lr = tc.learning_rate
    else:
        raise InputError(None, f"train.lr_schedule: unknown value {tc.lr_schedule!r}")
    return optax.chain(
        optax.clip_by_global_norm(tc.grad_clip_norm),
        optax.adamw(lr, weight_decay=tc.weight_decay),
    )


def stage_of_epoch(cfg: Config, epoch: int) -> str:
    return "mse" if epoch < cfg.train.mse_epochs else "nll"


def make_loss_fn(cfg: Config, stage: str):
    """``loss_fn(outputs, batch) -> (loss, parts)`` for a stage (``"mse"`` or ``"nll"``).

    ``loss = w_traj · (MSE | NLL of the true maneuver's mode) + w_maneuver · CE(lat, lon)
    + w_eps · ε-loss + w_nbr · MSE(Ω's neighbour futures)``; every term a masked mean.
    """
    if stage not in STAGES:
        raise ValueError(stage)
    tc = cfg.train

    def loss_fn(out: model.Outputs, batch: dict):
        parts = losses.loss_terms(out, batch)
        traj = parts["mse"] if stage == "mse" else parts["nll"]
        total = tc.traj_weight * traj
        if "maneuver_ce" in parts:
            total = total + tc.maneuver_weight * parts["maneuver_ce"]
        if "eps" in parts:
            total = total + tc.eps_weight * parts["eps"]
        if "nbr_mse" in parts:
            total = total + tc.nbr_weight * parts["nbr_mse"]
        return total, parts

    return loss_fn


def make_mesh(devices=None) -> Mesh:
    """A 1-D data-parallel mesh (axis ``data``) over ``devices`` (default: every process's,
    :func:`~cdstraj_jax.training.distributed.global_devices`)."""
    return Mesh(np.asarray(distributed.global_devices() if devices is None else devices), ("data",))


def make_train_step(
    cfg: Config, optimizer: optax.GradientTransformation, stage: str, mesh: Mesh | None = None
):
    """The jitted train step ``step(state, batch, base_key) -> (state, metrics)``.

    The batch is split over the mesh's ``data`` axis and the state replicated (GSPMD inserts
    the gradient all-reduce); the state is donated. The step's key is
    ``fold_in(base_key, state.step)``.
    """
    loss_fn = make_loss_fn(cfg, stage)
    schedule = model.default_schedule(cfg)
    sampler = model.default_sampler(cfg)
    train_units = cfg.diffusion.train_units

    def step(state: TrainState, batch: dict, base_key: jax.Array):
        TRACE_COUNTS["train_step"] += 1
        key = jax.random.fold_in(base_key, state.step)

        def objective(params):
            out = model.apply(
                params,
                batch,
                key=key,
                train=True,
                schedule=schedule,
                sampler=sampler,
                num_units=train_units,
            )
            return loss_fn(out, batch)

        (loss, parts), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema
        if ema is not None:
            ema = ema_update(ema, params, ema_decay_at(cfg.train.ema_decay, state.step))
        gnorm = optax.tree.norm(grads)
        new = TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema=ema)
        # An update is accepted only if the loss, the gradient and every new parameter are
        # finite; otherwise the state stays as it was, so nothing non-finite is ever saved.
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        for leaf in jax.tree.leaves(params):
            finite &= jnp.all(jnp.isfinite(leaf))
        new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, state)
        metrics = {"loss": loss, "grad_norm": gnorm, "finite": finite, **parts}
        return new, metrics

    if mesh is None:
        return jax.jit(step, donate_argnums=0)
    replicated = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))
    return jax.jit(
        step,
        in_shardings=(replicated, data, replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
    )


@functools.lru_cache(maxsize=8)
def compiled_steps(cfg: Config, total_steps: int, devices: tuple) -> tuple:
    """``(optimizer, mesh, {stage: step})`` for a config, cached so that runs of the same
    config in one process (a resume) compile once. Runs that differ in any key, the seed
    included, compile again: the parameters carry the whole config as static metadata."""
    optimizer = make_optimizer(cfg, total_steps)
    mesh = make_mesh(devices) if len(devices) > 1 else None
    return optimizer, mesh, {s: make_train_step(cfg, optimizer, s, mesh) for s in STAGES}


def init_state(cfg: Config, optimizer: optax.GradientTransformation) -> TrainState:
    """Fresh parameters (from ``key(train.seed)``) and optimizer state.

    Raises:
        InputError: ``train.ema_decay`` is outside ``(0, 1)`` (before any work).
    """
    decay = cfg.train.ema_decay
    if decay is not None and not 0.0 < decay < 1.0:
        raise InputError(None, f"train.ema_decay: {decay!r} is not in (0, 1)")
    init_key = jax.random.fold_in(jax.random.key(cfg.train.seed), 1_000_003)
    params = model.init(init_key, cfg)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=optimizer.init(params),
        ema=_ema_init(cfg, params),
    )


def _ema_init(cfg: Config, params: model.Params) -> model.Params | None:
    if cfg.train.ema_decay is None:
        return None
    # A copy, not the same arrays: the train step donates the state, both fields included.
    return jax.tree.map(jnp.copy, params)


def check_choice(key: str, value: str | None, choices: tuple[str, ...]) -> None:
    """Raises :class:`InputError` unless ``value`` (of the config key ``key``) is ``None`` (the
    key's default) or one of ``choices``."""
    if value not in (None, *choices):
        raise InputError(None, f"{key}: unknown value {value!r} (one of {', '.join(choices)})")


EARLY_STOPPING_AGAINST = ("best", "stage_best")
"""The ``train.early_stopping_against`` values: what a validation must beat to reset the
patience count (the best so far over all stages, or the best so far in its own stage)."""
CHECKPOINT_SELECTIONS = ("val", "last")
"""The ``train.checkpoint_selection`` values: the best validation, or the newest epoch."""
LAST_METRIC = "-step"
"""The best checkpoint's ranking under ``checkpoint_selection="last"``: minus its step, so the
newest epoch's is always the lowest and the checkpointer keeps it."""


def _check_split(ds: SampleDataset, cfg: DataConfig) -> None:
    """Raises if the samples were windowed with another explicit scene split than ``cfg``'s
    (e.g. the ordinary windows trained with ``configs/ngsim_refit.py``, which would train on
    the training scenes only and call it a refit). Samples of a hashed split (``None``, as the
    SUMO pre-training windows) train under any config."""
    have = ds.manifest["data_config"].get("split_scenes")
    want = json.loads(json.dumps(cfg.split_scenes)) if cfg.split_scenes is not None else None
    if have is not None and want is not None and have != want:
        raise InputError(
            ds.path / MANIFEST,
            "field 'data_config.split_scenes': the samples were windowed with another scene "
            "split than the config's data.split_scenes (window them with this config)",
        )


def init_from_run(
    state: TrainState,
    optimizer: optax.GradientTransformation,
    workdir: str,
    which: str | None = None,
) -> TrainState:
    """``state`` with the parameters of ``workdir``'s best (or last) checkpoint (its average,
    if it kept one) and a fresh optimizer; this run's average, if it keeps one, starts from
    them too.

    Args:
        which: ``"best"`` (or ``None``) or ``"last"``: ``train.init_from_checkpoint``.

    Raises:
        InputError: ``which`` is neither, ``workdir`` is not a run, or its parameters do not
            fit this model.
    """
    from cdstraj_jax.evaluation.evaluate import load_run

    check_choice("train.init_from_checkpoint", which, CHECKPOINT_KINDS)
    _, pre, _ = load_run(workdir, which=which or "best")
    want = jax.tree.map(lambda x: (x.shape, x.dtype), state.params.state)
    got = jax.tree.map(lambda x: (x.shape, x.dtype), pre.state)
    if jax.tree.structure(want) != jax.tree.structure(got) or jax.tree.leaves(
        want
    ) != jax.tree.leaves(got):
        diff = config_diff(to_dict(pre.arch.model), to_dict(state.params.arch.model))
        raise InputError(
            workdir,
            f"train.init_from: its parameters do not fit this model (model config differs: {diff})",
        )
    params = dataclasses.replace(state.params, state=pre.state)
    return TrainState(
        step=state.step,
        params=params,
        opt_state=optimizer.init(params),
        ema=None if state.ema is None else jax.tree.map(jnp.copy, params),
    )


PREFETCH_BATCHES = 2
"""Device batches the training feed prepares ahead of the step."""


def train_batch(
    ds: SampleDataset,
    cfg: Config,
    epoch: int,
    start_batch: int = 0,
    *,
    num_readers: int = 1,
    reader_index: int | None = None,
):
    """The batches of one training epoch (with the deterministic mirror augmentation).

    Args:
        num_readers: the readers the epoch's shards are dealt to (``SampleDataset.batches``).
        reader_index: ``None``: the global batches (every reader's rows, reader 0 first);
            ``p``: only reader ``p``'s rows of each, as process ``p`` of a multi-process run
            feeds them. A sample is mirrored or not by its row in the global batch, so the
            readers together augment as the global batch is augmented.
    """
    tc = cfg.train
    offset = 0 if reader_index is None else reader_index * (tc.batch_size // num_readers)
    for b, batch in enumerate(
        ds.batches(
            "train",
            tc.batch_size,
            seed=tc.seed,
            epoch=epoch,
            start_batch=start_batch,
            num_readers=num_readers,
            reader_index=reader_index,
        ),
        start=start_batch,
    ):
        if tc.mirror_prob > 0:
            rng = np.random.default_rng([tc.seed, epoch, b])
            # This reader's rows of the global batch's draws (all of them for reader None).
            draws = rng.random(offset + len(batch["agent_id"]))[offset:]
            flip = draws < tc.mirror_prob
            mirrored = mirror_batch(
                batch, grid_lon_cells=cfg.data.grid_lon_cells, grid_lanes=cfg.data.grid_lanes
            )
            batch = {
                k: np.where(flip.reshape((-1,) + (1,) * (np.ndim(v) - 1)), mirrored[k], v)
                if k in mirrored and np.ndim(v) >= 1 and k not in ("scene", "dataset")
                else v
                for k, v in batch.items()
            }
        yield b, batch


def _device_batch(batch: dict, mesh: Mesh | None):
    """The step's input arrays: ``batch`` as numpy without a mesh; with one, the global batch
    split over its ``data`` axis, of which ``batch`` holds this process's rows (all of them in
    a one-process run): ``jax.make_array_from_process_local_data``, so that each process puts
    only its own devices' rows."""
    keys = model.TRAIN_KEYS + model.LOSS_KEYS
    missing = [k for k in keys if k not in batch]
    if missing:
        raise InputError(None, f"batch lacks {missing}")
    arrays = {k: np.asarray(batch[k]) for k in keys}
    if mesh is None:
        return arrays
    sharding = NamedSharding(mesh, P("data"))
    local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    return {
        k: jax.make_array_from_process_local_data(
            sharding, v, (len(v) * mesh.devices.size // local, *v.shape[1:])
        )
        for k, v in arrays.items()
    }


class _Interrupt:
    """Turns SIGINT/SIGTERM into a flag the loop checks between steps."""

    def __init__(self):
        self.flag = None

    def __enter__(self):
        self.old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: no handlers, no interruption
                pass
        return self

    def _handle(self, signum, frame):
        self.flag = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self.old.items():
            signal.signal(sig, handler)


class MetricsLog:
    """Metrics to ``WORKDIR/metrics.jsonl`` and TensorBoard event files in ``WORKDIR/tb``."""

    def __init__(self, workdir: Path, *, tensorboard: bool = True):
        self.file = open(workdir / "metrics.jsonl", "a")  # noqa: SIM115 - closed in close()
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(workdir / "tb"))

    def write(self, record: dict):
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            prefix = record.get("kind", "step")
            for k, v in record.items():
                if isinstance(v, int | float) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{prefix}/{k}", v, record["step"])

    def close(self):
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def has_checkpoint(workdir: str | Path) -> bool:
    """Whether ``workdir`` holds a checkpoint to resume from (a run killed before its first save
    leaves an empty ``checkpoints/last``, which is nothing to resume)."""
    last = Path(workdir) / "checkpoints" / "last"
    return last.is_dir() and any(last.iterdir())


def prepare_workdir(workdir: Path, cfg: Config, *, resume: bool, write_config: bool = True) -> None:
    """Checks ``workdir`` against ``cfg`` before any work; writes ``config.json`` (unless
    ``write_config`` is false: the processes of a multi-process run other than process 0).

    Raises:
        InputError: the workdir was made with another config, or holds checkpoints and
            ``resume`` is false, or ``resume`` is asked for with nothing to resume.
    """
    cfg_path = workdir / "config.json"
    if cfg_path.exists():
        saved = json.loads(cfg_path.read_text())
        diff = config_diff(saved, to_dict(cfg))
        if diff:
            key, (a, b) = next(iter(diff.items()))
            raise InputError(
                cfg_path,
                f"workdir was made with another config ('{key}': {a!r} there, {b!r} now; "
                f"{len(diff)} difference(s)); use a new --workdir",
            )
    has_ckpt = has_checkpoint(workdir)
    if has_ckpt and not resume:
        raise InputError(
            workdir, "holds checkpoints; pass --resume to continue it, or use a new --workdir"
        )
    if resume and not has_ckpt:
        raise InputError(workdir, "--resume: no checkpoint to resume from")
    workdir.mkdir(parents=True, exist_ok=True)
    if write_config:
        write_json(cfg_path, to_dict(cfg))


class _NoLog:
    """The metrics log of the processes other than process 0 of a multi-process run."""

    def write(self, record: dict):
        pass

    def close(self):
        pass


def data_readers(cfg: Config) -> int:
    """The readers the training batches are read by: ``train.data_readers``, or one per
    process where it is None.

    Raises:
        InputError: fewer than one, ``train.batch_size`` does not divide by it, or a
            multi-process run asks for another count than its process count (process ``p``
            reads reader ``p``'s rows).
    """
    tc = cfg.train
    processes = jax.process_count()
    readers = processes if tc.data_readers is None else tc.data_readers
    if readers < 1:
        raise InputError(None, f"train.data_readers: value {readers} (at least 1, or null)")
    if tc.batch_size % readers:
        raise InputError(
            None, f"train.batch_size {tc.batch_size} is not divisible by {readers} data readers"
        )
    if processes > 1 and readers != processes:
        raise InputError(
            None,
            f"train.data_readers: value {readers} in a run of {processes} processes "
            "(each process reads one reader's rows; use null)",
        )
    return readers


def _copy(tree):
    """A copy of a state on its devices, safe from the next step's donation."""
    return jax.tree.map(jnp.copy, tree)


def _diverged(step, loss, gnorm, ckpt, workdir, *, what="loss") -> TrainingDiverged:
    last = ckpt.latest_step()
    kept = (
        f"The last good checkpoint is step {last} in {workdir / 'checkpoints' / 'last'}"
        if last is not None
        else "No checkpoint was saved before it"
    )
    value = f"{what} {loss}" + ("" if gnorm is None else f", gradient norm {gnorm}")
    return TrainingDiverged(
        f"step {step}: {value}, or the update, is not finite; stopped (the update was not "
        f"applied). {kept}"
    )


def train(cfg: Config, workdir: str, data_dir: str, **kwargs) -> dict:
    """Trains ``cfg`` on the samples in ``data_dir`` into ``workdir`` (see :func:`_train`),
    holding the workdir's lock (:func:`cdstraj_jax.io.directory_lock`): a second ``train`` on
    the same workdir is refused in one line while this one runs. In a multi-process run
    process 0 holds it. A workdir that this call made and left empty is removed."""
    workdir = Path(workdir)
    validate_config(cfg)  # built in Python, not through override(): checked here
    if not distributed.is_primary():
        return _train(cfg, workdir, data_dir, **kwargs)
    created = not workdir.exists()
    try:
        with directory_lock(workdir, "cdstraj train"):
            return _train(cfg, workdir, data_dir, **kwargs)
    except BaseException:
        if created and workdir.is_dir() and {p.name for p in workdir.iterdir()} <= {LOCK_NAME}:
            shutil.rmtree(workdir, ignore_errors=True)
        raise


def _train(
    cfg: Config,
    workdir: str,
    data_dir: str,
    *,
    resume: bool = False,
    progress: bool = True,
    stop_after_steps: int | None = None,
) -> dict:
    """Trains ``cfg`` on the samples in ``data_dir``; checkpoints and logs into ``workdir``.

    Args:
        stop_after_steps: stop (as an interrupt would: checkpoint, clean exit) once this many
            steps have been taken in total — for tests and for splitting a run.

    In a multi-process run (:func:`cdstraj_jax.training.distributed.initialize` first) every
    process calls this with the same arguments and one shared ``workdir`` (a file system that
    every process sees: orbax writes each checkpoint's arrays once, from the processes that
    hold them, and process 0 its metadata); process 0 alone writes ``config.json``, the
    metrics, TensorBoard and the progress bar. Each process validates on its own with its copy
    of the (replicated) parameters, so every process takes the same checkpoint and stopping
    decisions.

    Returns:
        A summary: ``status`` (``"done"``, ``"early_stopped"`` or ``"interrupted"``),
        ``step``, ``best``, the workdir, and ``train_s``: this run's wall time in seconds over
        all of its sessions (a resumed run adds the time up to its last checkpoint, which is
        where it resumed from; the work an interruption discards is not counted).

    Raises:
        InputError: bad data, config, workdir or checkpoint — before any training work.
        TrainingDiverged: a non-finite loss or gradient (the last good checkpoint is kept).
    """
    t_start = time.perf_counter()
    workdir = Path(workdir)
    tc = cfg.train
    # Even where unused (no init_from), a typo is an error.
    check_choice("train.init_from_checkpoint", tc.init_from_checkpoint, CHECKPOINT_KINDS)
    check_choice("train.early_stopping_against", tc.early_stopping_against, EARLY_STOPPING_AGAINST)
    check_choice("train.checkpoint_selection", tc.checkpoint_selection, CHECKPOINT_SELECTIONS)
    against_stage = tc.early_stopping_against == "stage_best"
    select_last = tc.checkpoint_selection == "last"
    if select_last and tc.early_stopping_patience is not None:
        raise InputError(
            None,
            f"train.early_stopping_patience: value {tc.early_stopping_patience} with "
            "train.checkpoint_selection 'last' (no validation picks the checkpoint; use null)",
        )
    ds = SampleDataset(data_dir)
    ds.check_compatible(cfg.data)
    _check_split(ds, cfg.data)
    n_train = ds.num_samples("train")
    if n_train == 0:
        raise InputError(data_dir, "split 'train' has no samples")
    n_val = ds.num_samples("val")
    if n_val == 0 and not select_last:
        raise InputError(
            data_dir,
            "split 'val' has no samples to pick the best checkpoint "
            "(train.checkpoint_selection 'last' trains without one)",
        )
    devices = distributed.global_devices()
    if len(devices) > 1 and tc.batch_size % len(devices):
        raise InputError(
            None, f"train.batch_size {tc.batch_size} is not divisible by {len(devices)} devices"
        )
    readers = data_readers(cfg)
    multiprocess = jax.process_count() > 1
    reader_index = jax.process_index() if multiprocess else None
    primary = distributed.is_primary()
    # One reader's run calls train_batch as it did before readers existed.
    reading = {} if readers == 1 else {"num_readers": readers, "reader_index": reader_index}
    steps_per_epoch = ds.num_batches("train", tc.batch_size, num_readers=readers)
    epochs = tc.mse_epochs + tc.nll_epochs
    total_steps = epochs * steps_per_epoch
    optimizer, mesh, steps = compiled_steps(cfg, total_steps, devices)
    state = init_state(cfg, optimizer)  # the structure to restore into, too
    if tc.init_from is not None and not resume:
        state = init_from_run(state, optimizer, tc.init_from, tc.init_from_checkpoint)
    prepare_workdir(workdir, cfg, resume=resume, write_config=primary)
    # Every process has checked the workdir before any makes its checkpoint directories.
    distributed.barrier("cdstraj:prepare_workdir")
    ckpt = Checkpointer(workdir, max_to_keep=tc.keep_checkpoints)
    epoch, start_batch, stale = 0, 0, 0  # stale: validations since the last new best
    stage_best = math.inf  # the best validation so far in the current stage
    prior_s = 0.0  # wall time of earlier sessions, up to the checkpoint resumed from
    # A fresh and a restored state must reach the jitted step with the same (committed)
    # sharding, or the first step after a resume compiles again; the restore reads into the
    # target's sharding (across processes: every process its devices' copy).
    replicated = NamedSharding(mesh if mesh is not None else make_mesh(devices[:1]), P())
    state = distributed.replicate(state, replicated)
    if resume:
        ckpt_readers = ckpt.read_meta().get("readers")
        if ckpt_readers is not None and ckpt_readers != readers:
            raise InputError(
                workdir,
                f"--resume: the run read its batches with {ckpt_readers} data reader(s), this "
                f"one would with {readers} (another batch order; set train.data_readers)",
            )
        state, meta = ckpt.restore(state)
        epoch, start_batch = int(meta["epoch"]), int(meta["batch"])
        # Early stopping continues where it was, so a resumed run stops where an
        # uninterrupted one would (checkpoints from before it was saved restart at 0).
        stale = int(meta.get("stale", 0))
        if meta.get("stage_best") is not None:
            stage_best = float(meta["stage_best"])
        # Checkpoints from before the time was saved count from this session on.
        prior_s = float(meta.get("train_s", 0.0))
    base_key = jax.random.key(tc.seed)
    # Step keys are fold_in(base_key, step); validation draws from a stream no step reaches.
    val_key = jax.random.fold_in(base_key, np.uint32(2**32 - 1))
    state = distributed.replicate(state, replicated)
    log = MetricsLog(workdir, tensorboard=tc.tensorboard) if primary else _NoLog()
    bar = None
    if progress and primary:
        from tqdm import tqdm

        bar = tqdm(
            total=total_steps,
            initial=int(state.step),
            desc="train",
            unit="step",
            dynamic_ncols=True,
        )
    status, t_last, n_last = "done", time.perf_counter(), int(state.step)
    step_i = int(state.step)

    def train_s():  # this run's wall time so far, over all of its sessions
        return prior_s + time.perf_counter() - t_start

    def meta_at(e, b):
        return {
            "epoch": e,
            "batch": b,
            "step": step_i,
            "stage": stage_of_epoch(cfg, min(e, epochs - 1)),
            "stale": stale,
            "stage_best": stage_best if math.isfinite(stage_best) else None,
            "train_s": train_s(),
            "readers": readers,
        }

    feed, stopped_by = None, None
    compiled: set[str] = set()  # the stages whose step has run once (compiled)
    try:
        with _Interrupt() as interrupt:
            while epoch < epochs:
                stage = stage_of_epoch(cfg, epoch)
                # The NLL stage changes the objective, and its first epoch usually scores
                # worse than the MSE stage's best; counting those validations against the
                # new stage would stop it before its σ has trained.
                new_stage = epoch > 0 and stage != stage_of_epoch(cfg, epoch - 1)
                if new_stage:
                    stage_best = math.inf
                    if tc.early_stopping_per_stage:
                        stale = 0
                # Reading, mirroring and the host-to-device copy run in a background thread,
                # a batch or two ahead of the step.
                feed = Prefetch(
                    (
                        (b, _device_batch(batch, mesh))
                        for b, batch in train_batch(ds, cfg, epoch, start_batch, **reading)
                    ),
                    PREFETCH_BATCHES,
                )
                pending = None  # a periodic checkpoint waiting for its loss to be finite
                for b, device_batch in feed:
                    first = stage not in compiled
                    if first and bar is not None:
                        bar.set_description(f"compiling the {stage} step")
                    state, metrics = steps[stage](state, device_batch, base_key)
                    step_i += 1
                    loss = float(metrics["loss"])
                    if first:
                        compiled.add(stage)
                        if bar is not None:
                            # the compile is not training time: the rate and ETA leave it out
                            bar.unpause()
                            bar.set_description(f"train ({stage})")
                    gnorm = float(metrics["grad_norm"])
                    if not (bool(metrics["finite"]) and math.isfinite(gnorm)):
                        raise _diverged(step_i, loss, gnorm, ckpt, workdir)
                    if pending is not None:
                        # This step's loss was computed with the pending state's parameters:
                        # they are good, so it is saved (a state whose parameters give a
                        # non-finite loss, such as 1e30 after a huge step, is never saved).
                        ckpt.save(*pending)
                        pending = None
                    # After an epoch's last batch the position is (epoch, steps_per_epoch), not
                    # (epoch + 1, 0): a run resumed from there still validates this epoch.
                    position = (epoch, b + 1)
                    if step_i % tc.log_every_steps == 0 or step_i == total_steps:
                        now = time.perf_counter()
                        rate = (step_i - n_last) / max(now - t_last, 1e-9)
                        t_last, n_last = now, step_i
                        rec = {
                            "kind": "step",
                            "step": step_i,
                            "epoch": epoch,
                            "stage": stage,
                            "steps_per_s": rate,
                        }
                        rec.update({k: float(v) for k, v in metrics.items() if k != "finite"})
                        log.write(rec)
                        if bar is not None:
                            bar.set_postfix(loss=f"{loss:.3f}", stage=stage, sps=f"{rate:.1f}")
                    if bar is not None:
                        bar.update(1)
                    if step_i % tc.checkpoint_every_steps == 0:
                        pending = (step_i, _copy(state), meta_at(*position))
                    # Every process stops at the same step, whichever of them had the signal.
                    stop = distributed.any_process(bool(interrupt.flag))
                    if stop or (stop_after_steps is not None and step_i >= stop_after_steps):
                        ckpt.save(step_i, state, meta_at(*position))
                        status, stopped_by = "interrupted", interrupt.flag
                        break
                # A pending checkpoint is of this last step, which the epoch's end saves (after
                # its validation) or the interrupt has just saved.
                pending = None
                feed.close()
                if status == "interrupted":
                    break
                start_batch = 0
                epoch += 1
                validate = epoch % tc.eval_every_epochs == 0 or epoch == epochs
                validated = validate and n_val > 0
                metric = None
                if validated:
                    # Across processes each validates on its own copy of the parameters
                    # (the same numbers everywhere, so the same decisions).
                    eval_params = state.eval_params
                    if multiprocess:
                        eval_params = distributed.local_copy(eval_params)
                    val = evaluate_params(
                        eval_params,
                        ds,
                        cfg,
                        "val",
                        jax.random.fold_in(val_key, epoch),
                        num_units=tc.val_num_units,
                        max_batches=tc.val_max_batches,
                    )
                    rec = {"kind": "epoch", "step": step_i, "epoch": epoch, "stage": stage}
                    rec.update({f"val_{k}": v for k, v in val.items()})
                    log.write(rec)
                    metric = rec.get(tc.best_metric)
                    if metric is not None and not math.isfinite(metric):
                        raise _diverged(step_i, metric, None, ckpt, workdir, what="validation")
                if select_last:
                    if not validated:  # so `cdstraj inspect` counts the epochs
                        log.write({"kind": "epoch", "step": step_i, "epoch": epoch, "stage": stage})
                    # Every epoch's end replaces the best, so an interrupted run still has
                    # its newest epoch to evaluate.
                    ckpt.save_best(step_i, state, meta_at(epoch, 0), -float(step_i), LAST_METRIC)
                    ckpt.save(step_i, state, meta_at(epoch, 0))
                elif validate:
                    if metric is not None and math.isfinite(metric):
                        new_best = ckpt.save_best(
                            step_i, state, meta_at(epoch, 0), metric, tc.best_metric
                        )
                        new_stage_best = metric < stage_best
                        stage_best = min(stage_best, metric)
                        stale = 0 if (new_stage_best if against_stage else new_best) else stale + 1
                    # After the patience update, so that a resume from here counts it.
                    ckpt.save(step_i, state, meta_at(epoch, 0))
                    patience = tc.early_stopping_patience
                    if patience is not None and stale >= patience and epoch < epochs:
                        status = "early_stopped"
                        break
        best = ckpt.best_value()
    finally:
        if feed is not None:
            feed.close()  # stops its thread wherever the loop left
        if bar is not None:
            bar.close()
        log.close()
        ckpt.close()
    return {
        "status": status,
        "step": step_i,
        "total_steps": total_steps,
        "workdir": str(workdir),
        # Under "last" no validation value picks the checkpoint: nothing to report as best.
        "best": {} if select_last else {tc.best_metric: best},
        "checkpoint_selection": tc.checkpoint_selection or "val",
        "train_s": train_s(),
        # The signal that stopped the run ("SIGTERM", "SIGINT"; None otherwise).
        "signal": stopped_by,
    }
