"""The simulated SUMO highway (needs the ``sim`` extra) and the bundled track table (does not)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cdstraj_jax.data import simulate as sim
from cdstraj_jax.data.bundled import BUNDLED, SUMO_CONGESTED, SUMO_HIGHWAY, bundled_tracks_path
from cdstraj_jax.data.formats import sumo as sumo_reader
from cdstraj_jax.data.schema import read_tracks, summarize_tracks
from cdstraj_jax.errors import InputError

needs_sumo = pytest.mark.skipif(
    importlib.util.find_spec("sumo") is None, reason="SUMO (the 'sim' extra) is not installed"
)

SHORT = sim.SimConfig(duration_s=60.0, warmup_s=60.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One short simulation: (fcd path, track table)."""
    if importlib.util.find_spec("sumo") is None:
        pytest.skip("SUMO (the 'sim' extra) is not installed")
    out = tmp_path_factory.mktemp("sim") / "run"
    fcd = sim.simulate(out, seed=1, config=SHORT)
    return fcd, sim.read_simulation(fcd)


@needs_sumo
def test_outputs_and_metadata(run):
    fcd, table = run
    assert fcd.name == "sumo_highway_seed1.xml"
    folder = fcd.parent
    for name in ("net.nod.xml", "net.edg.xml", "net.con.xml", "net.net.xml", "routes.rou.xml"):
        assert (folder / name).is_file(), name
    meta = json.loads((folder / "simulation.json").read_text())
    assert meta["sumo_version"] == sim.sumo_version()
    assert meta["config"]["seed"] == 1
    sumo_cmd = meta["commands"][1]
    for flag, value in (("--step-length", "0.1"), ("--lateral-resolution", "0.8"), ("--seed", "1")):
        assert sumo_cmd[sumo_cmd.index(flag) + 1] == value
    assert not list(folder.parent.glob(".run.*"))  # no temp dir left behind
    assert set(table.column("scene").to_pylist()) == {"sumo_highway_seed1"}
    t = table.column("t").to_numpy()
    assert t.min() >= SHORT.warmup_s - 1e-9
    assert t.max() <= SHORT.warmup_s + SHORT.duration_s + 1e-9
    frames = np.unique(table.column("frame").to_numpy())
    assert np.allclose(np.diff(frames), 1)  # every 0.1 s step is present


@needs_sumo
def test_lanes_types_and_lane_changes(run):
    _, table = run
    lanes = table.column("lane").to_numpy(zero_copy_only=False)
    counts = {int(k): int((lanes == k).sum()) for k in np.unique(lanes)}
    assert {1, 2, 3} <= set(counts)  # all three through lanes carry traffic
    assert set(counts) <= {1, 2, 3, 4}  # 4: acceleration/deceleration lane and ramps
    assert min(counts[k] for k in (1, 2, 3)) > 1000
    summary = summarize_tracks(table)
    assert summary["lane_changes"] > 10
    assert set(summary["agent_types"]) == {"car", "truck"}
    lengths = set(np.unique(table.column("length").to_numpy()).tolist())
    assert lengths == {s.length_m for s in SHORT.car_types + SHORT.truck_types}
    assert summary["lane_known_fraction"] == 1.0


@needs_sumo
def test_lane_changes_are_continuous(run):
    """On the straight middle section, y passes through intermediate values for seconds."""
    _, table = run
    cfg = SHORT
    agent = table.column("agent_id").to_numpy()
    lane = table.column("lane").to_numpy(zero_copy_only=False).astype(float)
    x = table.column("x").to_numpy()
    y = table.column("y").to_numpy()
    centre = {k: -(k - 0.5) * cfg.lane_width_m for k in (1, 2, 3)}
    x_lo = cfg.merge_x_m + cfg.accel_lane_m + 50
    x_hi = cfg.diverge_x_m - cfg.decel_lane_m - 50
    change = np.flatnonzero((agent[1:] == agent[:-1]) & (lane[1:] != lane[:-1])) + 1
    change = [
        i for i in change if x_lo < x[i] < x_hi and lane[i] in centre and lane[i - 1] in centre
    ]
    assert change, "no lane change on the middle section"
    smooth = 0
    for i in change:
        a, b = centre[int(lane[i - 1])], centre[int(lane[i])]
        window = slice(max(i - 60, 0), i + 60)
        same = agent[window] == agent[i]
        ys = y[window][same]
        between = ys[(ys > min(a, b) + 0.2) & (ys < max(a, b) - 0.2)]
        steps = np.abs(np.diff(y[window][same]))
        if len(np.unique(np.round(between, 2))) >= 10 and steps.max() < 0.3:
            smooth += 1
    assert smooth == len(change), f"{smooth} of {len(change)} lane changes continuous"


@needs_sumo
def test_deterministic_for_a_seed(run, tmp_path):
    _, table = run
    again = sim.read_simulation(sim.simulate(tmp_path / "again", seed=1, config=SHORT))
    assert again.equals(table)


@needs_sumo
def test_sumo_csv_output_reads_the_same(run, tmp_path):
    """Rerun the recorded command with a .csv FCD name: SUMO's own CSV gives the same table."""
    fcd, table = run
    meta = json.loads((fcd.parent / "simulation.json").read_text())
    cmd = list(meta["commands"][1])
    cmd[0] = sim.find_sumo()["sumo"]
    cmd[cmd.index("--fcd-output") + 1] = str(tmp_path / f"{meta['scene']}.csv")
    cmd[cmd.index("--log") + 1] = str(tmp_path / "sumo.log")
    subprocess.run(cmd, cwd=fcd.parent, check=True, capture_output=True)
    head = (tmp_path / f"{meta['scene']}.csv").read_text()[:200]
    assert head.startswith("timestep_time;vehicle_id;vehicle_x;vehicle_y;vehicle_angle;")
    csv = sumo_reader.read(
        [tmp_path / f"{meta['scene']}.csv"],
        net=fcd.parent / "net.net.xml",
        vtypes=[fcd.parent / "routes.rou.xml"],
    )
    assert csv.equals(table)


@needs_sumo
def test_simulate_tracks_writes_a_track_table(run, tmp_path):
    _, table = run
    out = tmp_path / "tracks.parquet"
    summary = sim.simulate_tracks(out, dataclasses.replace(SHORT, seed=1), fcd_dir=tmp_path / "s")
    assert read_tracks(out).equals(table)
    assert summary["rows"] == table.num_rows and summary["sumo_version"] == sim.sumo_version()
    assert Path(summary["fcd"]).is_file()
    with pytest.raises(FileExistsError):
        sim.simulate_tracks(out, SHORT)


@needs_sumo
def test_overwrite_and_failures_leave_nothing(run, tmp_path):
    fcd, _ = run
    with pytest.raises(FileExistsError):
        sim.simulate(fcd.parent, config=SHORT)
    bad = dataclasses.replace(SHORT, car_follow_model="NoSuchModel")
    with pytest.raises(RuntimeError, match="sumo failed"):
        sim.simulate(tmp_path / "bad", config=bad)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="sim geometry"):
        sim.simulate(tmp_path / "bad", config=dataclasses.replace(SHORT, accel_lane_m=2000.0))
    with pytest.raises(InputError, match="fcd_period_s"):
        sim.simulate(tmp_path / "bad", config=dataclasses.replace(SHORT, fcd_period_s=0.15))


def test_missing_sumo_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "sumo", None)  # `import sumo` raises ImportError
    monkeypatch.delenv("SUMO_HOME", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(sim.SumoNotFoundError, match=r"cdstraj-jax\[sim\]") as e:
        sim.find_sumo()
    assert isinstance(e.value, InputError) and "\n" not in str(e.value)  # CLI: one line, exit 2
    with pytest.raises(sim.SumoNotFoundError):
        sim.simulate(tmp_path / "out", config=SHORT)
    assert not (tmp_path / "out").exists()


def test_network_and_routes_xml_are_plain_and_parameterised():
    cfg = dataclasses.replace(SHORT, lanes=2, truck_share=0.0)
    net = sim.network_xml(cfg)
    assert net["edges"].count('numLanes="2"') == 3 and net["edges"].count('numLanes="3"') == 2
    assert 'key="cdstraj.lane" value="3"' in net["edges"]
    routes = sim.routes_xml(cfg)
    assert "truck" not in routes
    probabilities = [float(p) for p in re.findall(r'probability="([\d.]+)"', routes)]
    assert sum(probabilities) == pytest.approx(1.0)


# ---- the bundled track table (no SUMO needed)


def _readme_numbers(name: str) -> dict:
    """The counts the bundled README states for ``name`` (its own ``# `name` `` section)."""
    readme = (Path(bundled_tracks_path()).parent / "README.md").read_text()
    sections = re.split(r"^# `([\w.]+)`\s*$", readme, flags=re.M)
    section = dict(zip(sections[1::2], sections[2::2], strict=True))[name]
    found = {}
    for key in ("rows", "agents", "scenes", "lane changes"):
        m = re.search(rf"\|\s*{key}\s*\|\s*([\d,]+)\s*\|", section)
        assert m, f"README.md's {name} section has no '| {key} | N |' row"
        found[key] = int(m.group(1).replace(",", ""))
    return found


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_tracks_read_and_match_readme(name):
    path = bundled_tracks_path(name)
    assert path.name == name
    table = read_tracks(path)
    summary = summarize_tracks(table)
    documented = _readme_numbers(name)
    assert summary["rows"] == documented["rows"]
    assert summary["agents"] == documented["agents"]
    assert summary["scenes"] == documented["scenes"]
    assert summary["lane_changes"] == documented["lane changes"]
    assert set(summary["agent_types"]) == {"car", "truck"}
    assert set(table.column("dataset").to_pylist()) == {"sumo"}
    meta = json.loads(table.schema.metadata[b"cdstraj.provenance"])
    assert meta["seeds"] == list(range(documented["scenes"]))
    # 10 Hz, with enough track length for 3 s history + 5 s future windows.
    assert np.allclose(np.diff(np.unique(table.column("t").to_numpy()))[:5], 0.1)
    assert summary["duration_s"]["max_per_agent_s"] >= 8.0


def test_bundled_tables_fit_the_package_budget_and_the_demo_gets_the_congested_one():
    sizes = [bundled_tracks_path(name).stat().st_size for name in BUNDLED]
    assert sum(sizes) < 5 * 2**20  # the package's data budget
    assert bundled_tracks_path() == bundled_tracks_path(SUMO_CONGESTED)
    congested = summarize_tracks(read_tracks(bundled_tracks_path(SUMO_CONGESTED)))
    highway = summarize_tracks(read_tracks(bundled_tracks_path(SUMO_HIGHWAY)))
    # what the demo needs from it: denser traffic with more lane changes per agent
    assert congested["lane_changes"] / congested["agents"] > (
        highway["lane_changes"] / highway["agents"]
    )
    with pytest.raises(ValueError, match="no bundled track table"):
        bundled_tracks_path("ngsim.parquet")


@needs_sumo
def test_simulate_tracks_with_seeds_writes_one_scene_per_seed(tmp_path):
    out = tmp_path / "tracks.parquet"
    tiny = dataclasses.replace(SHORT, duration_s=10.0, warmup_s=30.0, seed=7)
    summary = sim.simulate_tracks(out, tiny, seeds=(1, 2), fcd_dir=tmp_path / "s")
    both = read_tracks(out)
    scenes = both.column("scene").to_pylist()
    assert set(scenes) == {"sumo_highway_seed1", "sumo_highway_seed2"}  # config.seed ignored
    assert summary["scenes"] == 2 and summary["rows"] == both.num_rows
    assert (tmp_path / "s" / "seed1" / "sumo_highway_seed1.xml").is_file()
    # each scene is the simulation of its seed on its own
    first = both.filter(np.asarray(scenes) == "sumo_highway_seed1")
    alone = sim.read_simulation(
        sim.simulate(tmp_path / "one", config=dataclasses.replace(tiny, seed=1))
    )
    assert first.num_rows == alone.num_rows > 0
    np.testing.assert_array_equal(first.column("x").to_numpy(), alone.column("x").to_numpy())
    second = both.filter(np.asarray(scenes) == "sumo_highway_seed2")
    assert second.num_rows > 0
    t = both.column("t").to_numpy()
    assert t.min() >= tiny.warmup_s - 1e-9 and t.max() <= tiny.warmup_s + tiny.duration_s + 1e-9
    with pytest.raises(InputError, match="repeated"):
        sim.simulate_tracks(tmp_path / "again.parquet", tiny, seeds=(1, 1))
    assert not (tmp_path / "again.parquet").exists()


def test_load_sim_config_reads_a_config_file_and_overrides(tmp_path):
    repo = Path(__file__).resolve().parents[1]
    cfg = sim.load_sim_config(repo / "configs" / "sumo_us101.py", ["lanes=4"], seed=3)
    assert isinstance(cfg, sim.SimConfig) and cfg.name == "sumo_us101"
    assert cfg.speed_limit_m_s == 20.0 and cfg.lanes == 4 and cfg.seed == 3
    cfg.validate()
    assert cfg.duration_s == 120.0
    assert sim.load_sim_config(None, duration_s=30.0) == sim.SimConfig(duration_s=30.0)
    assert sim.load_sim_config(None).duration_s == 600.0  # the CLI's long default recording
    with pytest.raises(InputError, match="main_flow"):
        sim.load_sim_config(None, ["main_flow=1"])
    with pytest.raises(InputError, match="not a SimConfig") as e:
        sim.load_sim_config(repo / "configs" / "ngsim.py")
    assert "ngsim.py" in str(e.value)


def test_cli_simulate_refuses_a_model_config_and_both_seed_flags(tmp_path, capsys):
    from cdstraj_jax.cli import main

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "t.parquet"
    args = ["simulate", "--out", str(out), "--config", str(repo / "configs" / "ngsim.py")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "ngsim.py" in err and "SimConfig" in err and "\n" not in err
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--out", str(out), "--seed", "1", "--seeds", "1", "2"])
    assert e.value.code == 2
    assert not out.exists()
