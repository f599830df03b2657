"""Running the SUMO highway scenario and reading what it wrote (``cdstraj simulate``).

:func:`simulate` writes the plain-XML network and demand of a :class:`SimConfig`
(:mod:`cdstraj_jax.data.sim_network`), builds the network with ``netconvert``, runs ``sumo``
with the sublane lane-change model and returns the path of the floating car data (FCD) it
wrote. :func:`read_simulation` turns that FCD into the canonical track table with
:mod:`cdstraj_jax.data.formats.sumo`; :func:`simulate_tracks` does both and writes the table
(``cdstraj simulate``). The scenario itself (the road, the vehicle types, the flows) is
:mod:`cdstraj_jax.data.sim_scenario`; its names are importable from here too.

SUMO is the optional ``sim`` extra (``pip install 'cdstraj-jax[sim]'``, the ``eclipse-sumo``
wheel). Nothing here is imported by the rest of the package, so everything else works without
it; :class:`SumoNotFoundError` says how to install it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import pyarrow as pa

from cdstraj_jax.data.sim_network import network_xml, routes_xml
from cdstraj_jax.data.sim_scenario import (
    CAR_TYPES,
    TRUCK_TYPES,
    SimConfig,
    VehicleTypeSpec,
    load_sim_config,
)
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import atomic_dir

__all__ = [
    "CAR_TYPES",
    "TRUCK_TYPES",
    "SimConfig",
    "SumoNotFoundError",
    "VehicleTypeSpec",
    "find_sumo",
    "load_sim_config",
    "network_xml",
    "read_simulation",
    "routes_xml",
    "simulate",
    "simulate_tracks",
    "sumo_version",
]

_INSTALL_HINT = (
    "install the 'sim' extra (pip install 'cdstraj-jax[sim]', which brings the eclipse-sumo "
    "wheel), or put SUMO's bin directory on PATH / set SUMO_HOME"
)


class SumoNotFoundError(InputError):
    """SUMO (``sumo`` and ``netconvert``) is not installed or cannot be found.

    An :class:`InputError` (with no path) so that the CLI reports it in one line, exit 2.
    """

    def __init__(self, message: str):
        super().__init__(None, message)


# --------------------------------------------------------------------------------------------
# Finding SUMO


def find_sumo() -> dict[str, str]:
    """Locates the ``sumo`` and ``netconvert`` binaries.

    Order: the ``eclipse-sumo`` wheel (``import sumo``; ``sumo.SUMO_HOME/bin``), then
    ``$SUMO_HOME/bin``, then ``PATH``. The wheel comes first because it is the version the
    ``sim`` extra pins (and the one the bundled data was made with).

    Returns:
        ``{"sumo": path, "netconvert": path, "home": SUMO_HOME or ""}``.

    Raises:
        SumoNotFoundError: none of them has both binaries.
    """
    homes = []
    try:
        import sumo as sumo_wheel  # the eclipse-sumo wheel

        homes.append(sumo_wheel.SUMO_HOME)
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        homes.append(os.environ["SUMO_HOME"])
    for home in homes:
        found = {b: os.path.join(home, "bin", b) for b in ("sumo", "netconvert")}
        if all(os.path.isfile(p) and os.access(p, os.X_OK) for p in found.values()):
            return {**found, "home": home}
    found = {b: shutil.which(b) for b in ("sumo", "netconvert")}
    if all(found.values()):
        return {**found, "home": os.environ.get("SUMO_HOME", "")}
    raise SumoNotFoundError(f"SUMO (sumo and netconvert) not found: {_INSTALL_HINT}")


def sumo_version(binaries: dict[str, str] | None = None) -> str:
    """The version of the ``sumo`` binary :func:`find_sumo` picks, e.g. ``"1.28.0"``."""
    binaries = binaries or find_sumo()
    out = _run([binaries["sumo"], "--version"], binaries, cwd=None).stdout
    m = re.search(r"Eclipse SUMO sumo (?:Version )?v?(\S+)", out)
    return m.group(1) if m else out.splitlines()[0].strip()


def _run(cmd: list[str], binaries: dict[str, str], cwd) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if binaries.get("home"):
        env["SUMO_HOME"] = binaries["home"]
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-5:])
        raise RuntimeError(f"{os.path.basename(cmd[0])} failed (exit {proc.returncode}): {tail}")
    return proc


# --------------------------------------------------------------------------------------------
# Running


def simulate(
    out_dir: str | os.PathLike,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    config: SimConfig | None = None,
    overwrite: bool = False,
) -> Path:
    """Builds the highway, runs SUMO and returns the path of the FCD XML it wrote.

    ``out_dir`` is built under a temporary name and renamed into place when complete. It then
    holds the plain-XML network (``net.nod.xml``, ``net.edg.xml``, ``net.con.xml``), the built
    network ``net.net.xml``, the demand ``routes.rou.xml``, SUMO's log ``sumo.log``, the FCD
    ``<scene>.xml`` and ``simulation.json`` (config, SUMO version and command lines).

    Args:
        out_dir: the output directory (must not exist unless ``overwrite``).
        seed: SUMO's random seed; overrides ``config.seed``.
        duration_s: recorded duration after the warm-up, seconds; overrides
            ``config.duration_s``.
        config: the scenario; :class:`SimConfig` defaults if omitted.
        overwrite: replace an existing ``out_dir``.

    Returns:
        The FCD path, ``out_dir / f"{config.scene}.xml"``.

    Raises:
        SumoNotFoundError: SUMO is not installed.
        InputError: the config cannot make a network.
        RuntimeError: netconvert or sumo failed (the message carries its last lines).
    """
    cfg = config or SimConfig()
    changes = {k: v for k, v in (("seed", seed), ("duration_s", duration_s)) if v is not None}
    cfg = dataclasses.replace(cfg, **changes)
    cfg.validate()
    binaries = find_sumo()
    version = sumo_version(binaries)
    out_dir = Path(out_dir)
    fcd_name = f"{cfg.scene}.xml"
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp makes it 0700
        net = network_xml(cfg)
        (tmp / "net.nod.xml").write_text(net["nodes"])
        (tmp / "net.edg.xml").write_text(net["edges"])
        (tmp / "net.con.xml").write_text(net["connections"])
        (tmp / "routes.rou.xml").write_text(routes_xml(cfg))
        netconvert = [
            binaries["netconvert"],
            "--node-files", "net.nod.xml",
            "--edge-files", "net.edg.xml",
            "--connection-files", "net.con.xml",
            "--output-file", "net.net.xml",
            "--no-turnarounds", "true",
            "--offset.disable-normalization", "true",
            "--seed", str(cfg.seed),
            "--no-warnings", "true",
        ]  # fmt: skip
        sumo = [
            binaries["sumo"],
            "--net-file", "net.net.xml",
            "--route-files", "routes.rou.xml",
            "--begin", "0",
            "--end", _fmt(cfg.warmup_s + cfg.duration_s),
            "--step-length", _fmt(cfg.step_s),
            "--lateral-resolution", _fmt(cfg.lateral_resolution_m),
            "--seed", str(cfg.seed),
            "--fcd-output", fcd_name,
            "--device.fcd.begin", _fmt(cfg.warmup_s),
            "--device.fcd.period", _fmt(cfg.fcd_period_s),
            "--collision.action", "warn",
            "--time-to-teleport", "-1",
            "--no-step-log", "true",
            "--log", "sumo.log",
        ]  # fmt: skip
        _run(netconvert, binaries, cwd=tmp)
        _run(sumo, binaries, cwd=tmp)
        meta = {
            "config": dataclasses.asdict(cfg),
            "scene": cfg.scene,
            "fcd": fcd_name,
            "net": "net.net.xml",
            "routes": "routes.rou.xml",
            "sumo_version": version,
            "commands": [
                [os.path.basename(netconvert[0]), *netconvert[1:]],
                [os.path.basename(sumo[0]), *sumo[1:]],
            ],  # fmt: skip
        }
        (tmp / "simulation.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out_dir / fcd_name


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def simulate_tracks(
    out: str | os.PathLike,
    config: SimConfig | None = None,
    *,
    overwrite: bool = False,
    fcd_dir: str | os.PathLike | None = None,
    seeds: tuple[int, ...] | None = None,
) -> dict:
    """Simulates, converts and writes the track table: ``cdstraj simulate``.

    Args:
        out: the Parquet track table to write (atomically, with
            :func:`cdstraj_jax.data.schema.write_tracks`).
        config: the scenario (:class:`SimConfig` defaults if omitted).
        overwrite: replace an existing ``out`` (and ``fcd_dir``).
        fcd_dir: keep the simulation directory (network, demand, FCD) there; by default it
            is built in a temporary directory and deleted.
        seeds: simulate the scenario once per seed (``config.seed`` is ignored) into
            ``<fcd_dir>/seed<N>`` and write one table with a scene per seed
            (``<name>_seed<N>``), so a scene-wise train/val/test split has scenes to split.

    Returns:
        ``{"out": ..., "fcd": ... or None, "sumo_version": ..., **summarize_tracks(table)}``.

    Raises:
        FileExistsError: ``out`` exists and not ``overwrite``.
        SumoNotFoundError, InputError, RuntimeError: as :func:`simulate`.
    """
    from cdstraj_jax.data.schema import merge_track_summaries, partial_track_summary
    from cdstraj_jax.data.track_store import TrackWriter

    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; refusing to overwrite (pass --overwrite)")
    cfg = config or SimConfig()
    if seeds is not None and len(set(seeds)) != len(seeds):
        raise InputError(None, f"--seeds {list(seeds)}: a seed is repeated")
    with tempfile.TemporaryDirectory(prefix="cdstraj-sim-") as tmp:
        sim_dir = Path(fcd_dir) if fcd_dir is not None else Path(tmp) / "sim"
        # One seed's table in memory at a time; nothing is written at `out` unless every
        # seed simulated (TrackWriter).
        summaries = []
        with TrackWriter(out) as writer:
            if seeds is None:
                fcd = simulate(sim_dir, config=cfg, overwrite=overwrite)
                version_dir = sim_dir
                table = read_simulation(fcd)
                writer.add(table, source=fcd)
                summaries.append(partial_track_summary(table))
            else:
                for seed in seeds:
                    run_cfg = dataclasses.replace(cfg, seed=seed)
                    fcd = simulate(sim_dir / f"seed{seed}", config=run_cfg, overwrite=overwrite)
                    table = read_simulation(fcd)
                    writer.add(table, source=fcd)
                    summaries.append(partial_track_summary(table))
                    del table
                fcd, version_dir = sim_dir, fcd.parent
        version = json.loads((version_dir / "simulation.json").read_text())["sumo_version"]
    return {
        "out": str(out),
        "fcd": str(fcd) if fcd_dir is not None else None,
        "sumo_version": version,
        **merge_track_summaries(summaries),
    }


def read_simulation(fcd_path: str | os.PathLike, **options) -> pa.Table:
    """Reads the FCD that :func:`simulate` wrote into the track table.

    Passes the run's network (lane counts and the ramps' ``cdstraj.lane`` numbers) and its
    vTypes (lengths, widths, classes) to :func:`cdstraj_jax.data.formats.sumo.read`.

    Args:
        fcd_path: the path :func:`simulate` returned.
        **options: further options for the reader (e.g. ``velocity="diff"``).
    """
    from cdstraj_jax.data.formats import sumo as sumo_reader

    fcd_path = Path(fcd_path)
    folder = fcd_path.parent
    options.setdefault("net", folder / "net.net.xml")
    options.setdefault("vtypes", [folder / "routes.rou.xml"])
    return sumo_reader.read([fcd_path], **options)
