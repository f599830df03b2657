"""Scaling of convert, windows and inspect: wall time and peak memory against the data's size.

Runs the ``cdstraj`` commands as a user would, each in its own process, and samples the
resident memory of that process and all its children (the windowing workers) every 50 ms;
the peak is the largest sum seen. One JSON line per (input, command), then a Markdown table;
``--figure`` draws time and peak memory against rows on log-log axes.

Usage:
    python benchmarks/scale_data.py --out out/scale           # builds the inputs (SUMO)
    python benchmarks/scale.py --data out/scale --work out/scale-bench \\
        --figure docs/figures/scaling.png

``--data`` is the directory that ``benchmarks/scale_data.py`` fills: each input set is a
subdirectory holding ``fcd/`` (SUMO FCD XML), ``ngsim/`` (NGSIM text) and ``tracks.parquet``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path


def tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and every descendant (from /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            ppid, pages = int(fields[1]), int(fields[21])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry))
        rss[int(entry)] = pages * os.sysconf("SC_PAGE_SIZE")
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo.extend(children.get(p, []))
    return total


def measure(cmd: list[str], *, env=None) -> dict:
    """Runs ``cmd``; its wall seconds, CPU seconds, peak tree RSS (bytes) and exit status."""
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    peak = 0
    done = threading.Event()

    def sample():
        nonlocal peak
        while not done.is_set():
            peak = max(peak, tree_rss(proc.pid))
            time.sleep(0.05)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out, err = proc.communicate()
    done.set()
    sampler.join()
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return {
        "cmd": " ".join(Path(c).name if i == 0 else c for i, c in enumerate(cmd)),
        "status": proc.returncode,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "peak_rss_mb": round(peak / 2**20, 1),
        "stderr_tail": err.decode(errors="replace").strip().splitlines()[-1:] if err else [],
        "stdout": out.decode(errors="replace"),
    }


def cdstraj(*args) -> list[str]:
    return [sys.executable, "-m", "cdstraj_jax.cli", *map(str, args)]


def run_set(name: str, src: Path, work: Path, commands: list[str]) -> list[dict]:
    """Every measured command on one input set."""
    work.mkdir(parents=True, exist_ok=True)
    results = []
    fcd = sorted((src / "fcd").rglob("*.xml")) if (src / "fcd").is_dir() else []
    fcd = [f for f in fcd if not f.name.startswith(("net.", "routes."))]
    ngsim = sorted((src / "ngsim").glob("*.txt")) if (src / "ngsim").is_dir() else []
    plan = []
    if "convert-sumo" in commands and fcd:
        plan.append(
            (
                "convert-sumo",
                cdstraj("convert", "sumo", *fcd, "--out", work / "sumo.parquet", "--overwrite"),
            )
        )
    if "convert-ngsim" in commands and ngsim:
        plan.append(
            (
                "convert-ngsim",
                cdstraj("convert", "ngsim", *ngsim, "--out", work / "ngsim.parquet", "--overwrite"),
            )
        )
    tracks = src / "tracks.parquet"
    if "inspect-tracks" in commands:
        plan.append(("inspect-tracks", cdstraj("inspect", tracks)))
    if "windows" in commands:
        shutil.rmtree(work / "samples", ignore_errors=True)
        plan.append(("windows", cdstraj("windows", tracks, "--out", work / "samples")))
    if "inspect-samples" in commands:
        plan.append(("inspect-samples", cdstraj("inspect", work / "samples")))
    for command, cmd in plan:
        r = measure(cmd)
        r.update(set=name, command=command)
        r.update(size_of(src, work, command))
        r.pop("stdout")
        results.append(r)
        print(json.dumps(r), flush=True)
    return results


def size_of(src, work, command) -> dict:
    import pyarrow.parquet as pq

    out = {"rows": pq.ParquetFile(src / "tracks.parquet").metadata.num_rows}
    manifest = work / "samples" / "manifest.json"
    if command.startswith(("windows", "inspect-samples")) and manifest.exists():
        m = json.loads(manifest.read_text())
        out["windows"] = sum(s["samples"] for s in m["splits"].values())
    return out


def table(results: list[dict]) -> str:
    lines = [
        "| input | rows | command | wall (s) | peak RSS (MB) | windows |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['set']} | {r['rows']:,} | `{r['command']}` | {r['wall_s']:.1f} | "
            f"{r['peak_rss_mb']:.0f} | {r.get('windows', '') and format(r['windows'], ',')} |"
        )
    return "\n".join(lines)


def figure(results: list[dict], path: Path) -> None:
    """Time and peak memory against rows, log-log; a set whose name ends in ``_one_scene`` is
    drawn as hollow markers (the same rows as one scene), the others joined by lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, command in enumerate(dict.fromkeys(r["command"] for r in results)):
        color = f"C{i}"
        rs = [r for r in results if r["command"] == command]
        many = sorted(
            (r for r in rs if not r["set"].endswith("_one_scene")), key=lambda r: r["rows"]
        )
        one = [r for r in rs if r["set"].endswith("_one_scene")]
        for ax, key in zip(axes, ("wall_s", "peak_rss_mb"), strict=True):
            ax.plot([r["rows"] for r in many], [r[key] for r in many], "o-", color=color,
                    label=command)  # fmt: skip
            ax.plot([r["rows"] for r in one], [r[key] for r in one], "o", color=color,
                    mfc="white", ms=8)  # fmt: skip
    axes[0].plot([], [], "o", color="grey", mfc="white", label="45 min as one scene")
    axes[0].set_ylabel("wall time (s)")
    axes[1].set_ylabel("peak resident memory of the process tree (MB)")
    axes[1].axhline(2048, color="grey", ls="--", lw=1)
    axes[1].text(1.05e6, 2100, "2 GB bound", color="grey", fontsize=8)
    millions = FuncFormatter(lambda v, _: f"{v / 1e6:g}M")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(millions)
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xticks([1e6, 3e6, 9e6])
        ax.set_xlabel("track-table rows (5, 15, 45 min)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("cdstraj convert / inspect / windows on the full-size simulated freeway, 2 cores")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def one_scene(src: Path, dest: Path, *, gap_s: float = 60.0) -> None:
    """The scenes of ``src/tracks.parquet`` laid end to end as ONE scene, into ``dest``.

    Scene ``i``'s times and frames are shifted past the end of scene ``i - 1`` plus ``gap_s``
    and its agent ids by ``i * 10**7``, so a 3 × 15-minute set becomes one 45-minute recording
    with the same rows: what shows that windowing's memory does not grow with a scene's length.
    Writes ``tracks.parquet`` and the NGSIM text of that scene (``ngsim/``).
    """
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from cdstraj_jax.data.formats.ngsim_text import write_ngsim
    from cdstraj_jax.data.schema import TRACK_SCHEMA
    from cdstraj_jax.data.track_store import scan_tracks

    dest.mkdir(parents=True, exist_ok=True)
    name = f"{src.name}_one_scene"
    t_shift, f_shift, index, scene, end_t, end_f = 0.0, 0, -1, None, 0.0, 0
    tmp = dest / ".tracks.parquet"
    with pq.ParquetWriter(tmp, TRACK_SCHEMA) as w:
        for piece in scan_tracks(src / "tracks.parquet"):
            s = piece.column("scene")[0].as_py()
            if s != scene:
                scene, index = s, index + 1
                dt = float(np.median(np.diff(piece.column("t").to_numpy()[:50]))) or 0.1
                t0 = float(pc.min(piece.column("t")).as_py())
                f0 = int(pc.min(piece.column("frame")).as_py())
                t_shift = (end_t + gap_s - t0) if index else 0.0
                f_shift = (end_f + int(round(gap_s / dt)) - f0) if index else 0
            t = pc.add(piece.column("t"), t_shift)
            frame = pc.add(piece.column("frame"), f_shift)
            end_t = max(end_t, float(pc.max(t).as_py()))
            end_f = max(end_f, int(pc.max(frame).as_py()))
            cols = {n: piece.column(n) for n in piece.column_names}
            cols.update(
                scene=pa.array([name] * piece.num_rows),
                t=t,
                frame=frame,
                agent_id=pc.add(piece.column("agent_id"), index * 10**7),
            )
            w.write_table(pa.table(cols).cast(TRACK_SCHEMA))
    tmp.replace(dest / "tracks.parquet")
    table = pq.read_table(dest / "tracks.parquet")
    write_ngsim(table, dest / "ngsim", overwrite=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="out/scale", help="input sets (benchmarks/scale_data.py)")
    p.add_argument("--work", default="out/scale-bench", help="outputs of the measured commands")
    p.add_argument("--sets", nargs="*", help="subdirectories of --data (default: all)")
    p.add_argument(
        "--commands",
        nargs="*",
        default=["convert-sumo", "convert-ngsim", "inspect-tracks", "windows", "inspect-samples"],
    )
    p.add_argument("--figure", help="write the log-log figure here")
    p.add_argument(
        "--from-results",
        nargs="*",
        help="JSON-lines files to draw and tabulate "
        "instead of measuring (later files replace earlier (set, command) entries)",
    )
    p.add_argument("--results", help="also write the JSON lines here")
    p.add_argument(
        "--one-scene",
        metavar="SET",
        help="first build SET_one_scene in --data: SET's scenes laid end to end as one scene",
    )
    args = p.parse_args()
    if args.one_scene:
        one_scene(Path(args.data) / args.one_scene, Path(args.data) / f"{args.one_scene}_one_scene")
    if args.from_results:
        merged: dict = {}
        for f in args.from_results:
            for line in Path(f).read_text().splitlines():
                r = json.loads(line)
                merged[(r["set"], r["command"])] = r
        print(table(list(merged.values())))
        if args.figure:
            figure(list(merged.values()), Path(args.figure))
        return
    data = Path(args.data)
    sets = args.sets or sorted(d.name for d in data.iterdir() if (d / "tracks.parquet").exists())
    results = []
    for name in sets:
        results += run_set(name, data / name, Path(args.work) / name, args.commands)
        if args.results:
            Path(args.results).write_text("".join(json.dumps(r) + "\n" for r in results))
    print(table(results))
    if args.figure:
        figure(results, Path(args.figure))


if __name__ == "__main__":
    main()
