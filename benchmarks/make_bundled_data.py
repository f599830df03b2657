"""Regenerates a bundled track table in ``cdstraj_jax/data/bundled/``.

Needs SUMO (the ``sim`` extra: ``pip install 'cdstraj-jax[sim]'``). Runs one short simulation
of :mod:`cdstraj_jax.data.simulate`'s highway per seed, converts each FCD with the SUMO reader,
keeps the road section around the on-ramp merge, rounds the floats (see ``ROUND``) and writes
one zstd-compressed track table. Same seeds, same SUMO version -> the same bytes::

    python benchmarks/make_bundled_data.py --dataset congested          # the demo's data
    python benchmarks/make_bundled_data.py --dataset highway            # free flow
    python benchmarks/make_bundled_data.py --dataset congested --check  # rebuild, compare bytes
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cdstraj_jax.data.bundled import SUMO_CONGESTED, SUMO_HIGHWAY, bundled_tracks_path
from cdstraj_jax.data.schema import (
    TRACK_SCHEMA,
    concat_tracks,
    read_tracks,
    summarize_tracks,
    validate_tracks,
)
from cdstraj_jax.data.sim_scenario import load_sim_config
from cdstraj_jax.data.simulate import SimConfig, read_simulation, simulate, sumo_version
from cdstraj_jax.io import atomic_path

SEEDS = tuple(range(10))
CONFIG = SimConfig(duration_s=30.0, warmup_s=90.0)
# configs/sumo_us101.py's congested merge (72 km/h limit, demand above the merge's capacity,
# a 100 m acceleration lane), recorded for 60 s after its warm-up, when the queues have formed.
CONGESTED = load_sim_config(
    Path(__file__).resolve().parents[1] / "configs" / "sumo_us101.py", duration_s=60.0
)
DATASETS = {"congested": (SUMO_CONGESTED, CONGESTED), "highway": (SUMO_HIGHWAY, CONFIG)}
X_RANGE_M = (450.0, 1050.0)  # the on-ramp's last 150 m, the acceleration lane, the merge
# Decimal places kept per column: SUMO writes positions and speeds in cm and angles in
# 0.01 degrees (--precision 2), so mm and 1e-5 rad lose nothing and compress ~2x better.
ROUND = {"x": 3, "y": 3, "vx": 3, "vy": 3, "heading": 5}
FLOAT_COLUMNS = ("t", "x", "y", "vx", "vy", "heading", "length", "width")


def build(work_dir: Path, *, seeds=SEEDS, config: SimConfig = CONFIG) -> tuple[pa.Table, int]:
    """Simulates every seed under ``work_dir``: ``(bundled track table, SUMO warnings)``."""
    tables = []
    warnings = 0
    for seed in seeds:
        fcd = simulate(work_dir / f"seed{seed}", seed=seed, config=config)
        warnings += (fcd.parent / "sumo.log").read_text().count("Warning:")
        table = read_simulation(fcd)
        x = table.column("x")
        keep = pc.and_(pc.greater_equal(x, X_RANGE_M[0]), pc.less_equal(x, X_RANGE_M[1]))
        table = table.filter(keep)
        for name, digits in ROUND.items():
            i = table.schema.get_field_index(name)
            table = table.set_column(i, TRACK_SCHEMA.field(name), pc.round(table[name], digits))
        tables.append(table)
    table = concat_tracks(tables, source=work_dir)
    validate_tracks(table, source=work_dir)
    return table, warnings


def provenance(seeds=SEEDS, config: SimConfig = CONFIG) -> dict:
    """What the file was made from (stored in the Parquet schema metadata)."""
    return {
        "generator": "benchmarks/make_bundled_data.py",
        "sumo_version": sumo_version(),
        "seeds": list(seeds),
        "x_range_m": list(X_RANGE_M),
        "round_decimals": ROUND,
        "config": dataclasses.asdict(config),
    }


def write(table: pa.Table, path: Path, meta: dict) -> None:
    """Writes ``table`` as zstd Parquet (floats without dictionaries), atomically."""
    validate_tracks(table, source=path)
    metadata = {**TRACK_SCHEMA.metadata, b"cdstraj.provenance": json.dumps(meta, sort_keys=True)}
    no_dict = [c for c in table.column_names if c not in FLOAT_COLUMNS]
    with atomic_path(path) as tmp:
        pq.write_table(
            table.replace_schema_metadata(metadata),
            tmp,
            compression="zstd",
            compression_level=9,
            use_dictionary=no_dict,
        )


def stats(path: Path) -> dict:
    """Size and counts of a written file (what the bundled README states).

    ``windows_*`` count the samples' ``t0`` candidates of the default windowing (10 Hz base
    grid, every frame; 3 s = 30 frames of history before ``t0``): ``_any`` with at least one
    future frame, ``_full`` with the whole 5 s (50 frames) future; ``_5hz`` every 2nd frame.
    """
    table = read_tracks(path)
    s = summarize_tracks(table)
    agents_per_scene = {}
    scene = table.column("scene").to_numpy(zero_copy_only=False)
    agent = table.column("agent_id").to_numpy()
    for name in np.unique(scene):
        agents_per_scene[str(name)] = int(len(np.unique(agent[scene == name])))
    key = np.char.add(scene.astype(str), agent.astype(str))
    _, frames = np.unique(key, return_counts=True)
    any_future = np.maximum(frames - 31, 0)
    full_future = np.maximum(frames - 80, 0)
    return {
        "bytes": path.stat().st_size,
        "rows": s["rows"],
        "scenes": s["scenes"],
        "agents": s["agents"],
        "agent_minutes": round(s["duration_s"]["total_agent_s"] / 60.0, 1),
        "lane_changes": s["lane_changes"],
        "agents_with_lane_change": s["agents_with_lane_change"],
        "agent_types_rows": s["agent_types"],
        "agents_per_scene": agents_per_scene,
        "windows_any": int(any_future.sum()),
        "windows_full": int(full_future.sum()),
        "windows_full_5hz": int(((full_future + 1) // 2).sum()),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dataset", choices=sorted(DATASETS), default="congested", help="default: %(default)s"
    )
    parser.add_argument("--out", type=Path, default=None, help="output file (default: bundled)")
    parser.add_argument("--check", action="store_true", help="rebuild and compare, write nothing")
    args = parser.parse_args(argv)
    name, config = DATASETS[args.dataset]
    target = bundled_tracks_path(name, must_exist=False)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        table, warnings = build(work / "sims", config=config)
        out = work / "check.parquet" if args.check else (args.out or target)
        write(table, out, provenance(config=config))
        info = stats(out)
        info["sumo_warnings"] = warnings
        if args.check:
            same = target.exists() and target.read_bytes() == out.read_bytes()
            info["identical_to_bundled"] = same
    info["seconds"] = round(time.perf_counter() - start, 1)
    print(json.dumps(info, indent=2))
    return 0 if not args.check or info["identical_to_bundled"] else 1


if __name__ == "__main__":
    sys.exit(main())
