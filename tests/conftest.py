"""Shared fixtures: the real CommonRoad NGSIM files and a synthetic-scene builder."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("CDSTRAJ_SHARED_DATA", REPO.parent / "shared" / "data"))
COMMONROAD_NGSIM = SHARED_DATA / "commonroad-ngsim"

# One persistent XLA compilation cache per test session, shared by its xdist workers. Many
# tests train the same tiny config through fresh jitted closures (a new run, a resume, a CLI
# subprocess), and each used to recompile the same train step (~40 s on 2 cores); the cache is
# keyed by the compiled program, so only identical programs share an executable. The session's
# first process (xdist's controller, which loads this file before it starts the workers) makes
# the directory and removes it at its end, so nothing compiled outlives the code that built it;
# the workers and the tests' subprocesses inherit it through the environment. A size limit turns
# on JAX's file lock (``filelock``), so one worker never reads an entry another is still
# writing. Programs that compile in under 0.5 s are not cached: writing and locking an entry
# for each of the few hundred small ones (initializers, metrics, restores; 0.1-0.3 s each) did
# not pay (the suite took 622 s with them, 437-470 s without). JAX reads these variables when it
# is first imported, by a test module after this file.
_XLA_CACHE = os.environ.get("CDSTRAJ_TEST_XLA_CACHE")
if _XLA_CACHE is None:
    _XLA_CACHE = tempfile.mkdtemp(prefix="cdstraj-jax-xla-cache-")
    os.environ["CDSTRAJ_TEST_XLA_CACHE"] = _XLA_CACHE
    atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"] = str(8 * 2**30)
# LLVM's optimisation of the generated CPU code is about half of a train step's compile time
# (docs/benchmarks.md) and none of its meaning: the tests check what programs compute, not how
# fast, so they compile at level 0. XLA's MLIR fusion emitters took about half of what was
# left (the tiny train step: 11-12 s at level 0, 4-7 s with its classic elemental emitters,
# the same loss to every digit), so the tests use the classic ones. Benchmarks and training
# keep XLA's defaults. Workers inherit the flags already set; each is added once.
for _flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}"

# The slowest files (each 30-180 s of a worker's time, most of it compiling), first. xdist
# hands the two workers whole files in collection order (``--dist loadfile`` with
# ``--no-loadscope-reorder``, in addopts): at the start the first and fourth to one worker,
# the second and third to the other, then the next file to whichever is free. Starting with
# these lets the many short files fill in around them and the workers finish together; in
# xdist's own order (most tests first) the long files with few tests came last and one worker
# idled for minutes. test_evaluation_run.py trains the tiny config as test_training.py's
# first test does, so it is fourth: on the same worker, it reuses that compiled train step
# and its predictions, which the two workers otherwise compiled side by side.
SLOWEST_FIRST = (
    "test_training.py",
    "test_models.py",
    "test_distributed.py",
    "test_evaluation_run.py",
    "test_crossval.py",
    "test_diffusion_sampling.py",
    "test_train_compiles.py",
    "test_ensemble.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def commonroad_ngsim() -> Path:
    """``../shared/data/commonroad-ngsim`` (skips where that folder is absent)."""
    if not COMMONROAD_NGSIM.is_dir():
        pytest.skip(f"real data not present at {COMMONROAD_NGSIM}")
    pytest.importorskip("commonroad")
    return COMMONROAD_NGSIM


def straight_agent(
    agent_id,
    *,
    x0,
    y0=0.0,
    speed=10.0,
    frames=range(0, 81),
    dt=0.1,
    heading=0.0,
    lane=None,
    accel=0.0,
    lateral_speed=0.0,
):
    """Rows of one agent on a straight line (scene frame), as a dict of lists."""
    f = np.asarray(list(frames))
    t = f * dt
    tr = t - t[0]
    along = x0 + speed * tr + 0.5 * accel * tr**2
    across = y0 + lateral_speed * tr
    c, s = np.cos(heading), np.sin(heading)
    x = c * along - s * across
    y = s * along + c * across
    v = speed + accel * tr
    lanes = np.full(len(f), -1) if lane is None else np.broadcast_to(np.asarray(lane), len(f))
    return {
        "agent_id": np.full(len(f), agent_id),
        "frame": f,
        "t": t,
        "x": x,
        "y": y,
        "vx": c * v - s * lateral_speed,
        "vy": s * v + c * lateral_speed,
        "heading": np.full(len(f), heading),
        "lane": np.asarray(lanes, dtype=float),
    }


def build_tracks(agents, *, scene="s", dataset="synthetic"):
    """A validated track table from agent row dicts (one scene)."""
    from cdstraj_jax.data.schema import make_track_table

    cols = {k: np.concatenate([a[k] for a in agents]) for k in agents[0]}
    n = len(cols["x"])
    cols.update(
        dataset=dataset,
        scene=scene,
        length=np.full(n, 4.5),
        width=np.full(n, 1.8),
        agent_type="car",
    )
    return make_track_table(cols)


def tiny_tracks(n_scenes=5):
    """``n_scenes`` 9.5 s scenes of four agents with lane changes and braking: a tiny training
    set (tests/test_training.py, test_distributed.py, test_evaluation_run.py)."""
    from cdstraj_jax.data.schema import concat_tracks

    tables = []
    for s in range(n_scenes):
        agents = []
        for a in range(4):
            lane = np.where(np.arange(95) < 40 + 5 * a, 1 + a % 3, 1 + (a + s) % 3)
            agents.append(
                straight_agent(
                    a + 1,
                    x0=9.0 * a,
                    y0=-3.7 * (a % 3),
                    frames=range(0, 95),
                    speed=10.0 + a + s,
                    accel=-0.4 * (a == 2),
                    lane=lane,
                )
            )
        tables.append(build_tracks(agents, scene=f"sc{s}"))
    return concat_tracks(tables)


@pytest.fixture
def tracks_builder():
    return build_tracks, straight_agent
