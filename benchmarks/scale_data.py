"""Builds the full-size simulated data set (issue #28): SUMO FCD, track table, NGSIM text.

Simulates ``configs/sumo_ngsim_scale.py`` (a congested 6-lane freeway with an on-ramp) once per
seed with :func:`cdstraj_jax.data.simulate.simulate`, converts each FCD with
:func:`~cdstraj_jax.data.simulate.read_simulation`, writes every scene as an NGSIM trajectory
text file with :func:`cdstraj_jax.data.formats.ngsim_text.write_ngsim` and all of them as one
track table (what ``cdstraj simulate --config configs/sumo_ngsim_scale.py --seeds 0 1 2``
writes, here with the FCD kept and each step timed), one seed in memory at a time. Layout of
``--out``::

    fcd/seed<N>/sumo_ngsim_scale_seed<N>.xml   the FCD (and the network, demand, SUMO log)
    ngsim/sumo_ngsim_scale_seed<N>.txt         one NGSIM text file per scene (feet)
    tracks.parquet                             the track table, one scene per seed
    summary.json                               the JSON lines printed

One JSON line per product (``product``, ``path``, ``rows``, ``vehicles``, ``bytes``,
``wall_s``; the FCD line also ``read_s``, the conversion to tracks) and a last ``summary`` line
(speed percentiles, lane changes, share of rows below 5 m/s, this process's peak RSS)::

    python benchmarks/scale_data.py                       # 3 seeds x 15 min -> out/scale
    python benchmarks/scale_data.py --minutes 5           # 1 seed x 5 min -> out/scale_5min
    python benchmarks/scale_data.py --minutes 15          # 1 seed x 15 min -> out/scale_15min
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

from cdstraj_jax.data.formats.ngsim_text import write_ngsim
from cdstraj_jax.data.schema import merge_track_summaries, partial_track_summary
from cdstraj_jax.data.simulate import load_sim_config, read_simulation, simulate
from cdstraj_jax.data.track_store import TrackWriter
from cdstraj_jax.io import write_json

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "sumo_ngsim_scale.py"
SEEDS = (0, 1, 2)


def _peak_rss_mib() -> int:
    """Peak resident memory of this process, MiB (not SUMO's: a child's ``ru_maxrss`` counts
    the pages of the Python process it was forked from)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def _emit(record: dict, lines: list) -> None:
    lines.append(record)
    print(json.dumps(record), flush=True)


def build(out: Path, *, seeds=SEEDS, duration_s: float | None = None, overwrite=False) -> list:
    """Simulates, converts and writes everything under ``out``; returns the JSON records.

    One seed's table is in memory at a time: each goes to its NGSIM file and to a
    :class:`~cdstraj_jax.data.track_store.TrackWriter`, as in ``simulate_tracks``.
    """
    cfg = load_sim_config(CONFIG, duration_s=duration_s)
    parquet = out / "tracks.parquet"
    if parquet.exists() and not overwrite:
        raise FileExistsError(f"{parquet}: exists; refusing to overwrite (pass --overwrite)")
    lines: list = []
    summaries, speeds = [], []
    parquet_s = 0.0
    start = time.perf_counter()
    with TrackWriter(parquet) as writer:
        for seed in seeds:
            t0 = time.perf_counter()
            fcd = simulate(out / "fcd" / f"seed{seed}", seed=seed, config=cfg, overwrite=overwrite)
            t1 = time.perf_counter()
            table = read_simulation(fcd)
            t2 = time.perf_counter()
            summaries.append(partial_track_summary(table))
            speeds.append(np.hypot(table.column("vx").to_numpy(), table.column("vy").to_numpy()))
            vehicles = summaries[-1]["agents"]
            _emit({"product": "fcd", "path": str(fcd), "rows": table.num_rows,
                   "vehicles": vehicles, "bytes": fcd.stat().st_size,
                   "wall_s": round(t1 - t0, 1), "read_s": round(t2 - t1, 1)}, lines)  # fmt: skip
            t_txt = time.perf_counter()
            (txt,) = write_ngsim(table, out / "ngsim", overwrite=overwrite)
            t3 = time.perf_counter()
            _emit({"product": "ngsim_txt", "path": str(txt), "rows": table.num_rows,
                   "vehicles": vehicles, "bytes": txt.stat().st_size,
                   "wall_s": round(t3 - t_txt, 1)}, lines)  # fmt: skip
            writer.add(table, source=fcd)
            del table
            parquet_s += time.perf_counter() - t3
        t0 = time.perf_counter()
    parquet_s += time.perf_counter() - t0  # TrackWriter.close: the parts into one file
    summary = merge_track_summaries(summaries)
    _emit({"product": "tracks", "path": str(parquet), "rows": summary["rows"],
           "vehicles": summary["agents"], "bytes": parquet.stat().st_size,
           "wall_s": round(parquet_s, 1)}, lines)  # fmt: skip
    speed = np.concatenate(speeds)
    _emit({
        "product": "summary",
        "config": str(CONFIG.relative_to(CONFIG.parent.parent)),
        "seeds": list(seeds),
        "duration_s": cfg.duration_s,
        "warmup_s": cfg.warmup_s,
        "scenes": summary["scenes"],
        "rows": summary["rows"],
        "vehicles": summary["agents"],
        "agent_types_rows": summary["agent_types"],
        "speed_m_s_p5_25_50_75_95": np.round(np.percentile(speed, [5, 25, 50, 75, 95]), 1).tolist(),
        "share_below_5_m_s": round(float((speed < 5.0).mean()), 3),
        "lane_changes": summary["lane_changes"],
        "vehicles_with_lane_change": summary["agents_with_lane_change"],
        "bytes": {
            "fcd": sum(r["bytes"] for r in lines if r["product"] == "fcd"),
            "ngsim_txt": sum(r["bytes"] for r in lines if r["product"] == "ngsim_txt"),
            "tracks": parquet.stat().st_size,
        },
        "wall_s": {
            "sumo": round(sum(r["wall_s"] for r in lines if r["product"] == "fcd"), 1),
            "read_fcd": round(sum(r["read_s"] for r in lines if r["product"] == "fcd"), 1),
            "write_ngsim": round(sum(r["wall_s"] for r in lines if r["product"] == "ngsim_txt"), 1),
            "write_parquet": lines[-1]["wall_s"],
            "total": round(time.perf_counter() - start, 1),
        },
        "peak_rss_mib": _peak_rss_mib(),
    }, lines)  # fmt: skip
    write_json(out / "summary.json", lines)
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=None, help="default out/scale, out/scale_<M>min")
    p.add_argument("--minutes", type=float, default=None, help="one seed (the first), this long")
    p.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    seeds = tuple(args.seeds)
    duration_s = None
    out = args.out or Path("out/scale")
    if args.minutes is not None:
        seeds, duration_s = seeds[:1], 60.0 * args.minutes
        out = args.out or Path(f"out/scale_{args.minutes:g}min")
    try:
        build(out, seeds=seeds, duration_s=duration_s, overwrite=args.overwrite)
    except FileExistsError as e:
        sys.exit(f"scale_data: {e}")


if __name__ == "__main__":
    main()
