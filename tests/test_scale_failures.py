"""Bad input in the middle of a large job: one line, exit status 2, nothing half-written."""

import errno

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cdstraj_jax import cli
from cdstraj_jax.data import dataset
from cdstraj_jax.data.formats.ngsim import COLUMNS
from cdstraj_jax.data.schema import TRACK_SCHEMA, read_tracks

BUNDLED = "cdstraj_jax/data/bundled/sumo_highway.parquet"


def leftovers(directory):
    """Everything in ``directory`` but the inputs: output files and hidden temporaries."""
    return sorted(p.name for p in directory.iterdir() if p.name != "in")


def ngsim_file(path, vehicles: int, frames: int = 60):
    """A small NGSIM trajectory file (feet, 10 Hz), ``vehicles`` in adjacent lanes."""
    rows = []
    for v in range(1, vehicles + 1):
        for f in range(frames):
            row = np.zeros(len(COLUMNS))
            row[:4] = (v, 100 + f, frames, 1118846000000 + 100 * (100 + f))
            row[4:6] = (6.0 + 12.0 * (v % 5), 40.0 * v + 44.0 * f * 0.1)  # Local_X, Local_Y
            row[8:11] = (15.0, 6.0, 2)  # length, width (ft), car
            row[11] = 44.0
            row[13] = 1 + v % 5
            rows.append(row)
    np.savetxt(path, np.asarray(rows), fmt="%.3f")


@pytest.mark.parametrize("workers_from_rows", [10**9, 0])
def test_a_nan_row_deep_in_the_table_leaves_no_sample_directory(
    tmp_path, capsys, monkeypatch, workers_from_rows
):
    # workers_from_rows 0: the worker-pool path even on this small table
    monkeypatch.setattr(dataset, "PARALLEL_MIN_ROWS", workers_from_rows)
    table = read_tracks(BUNDLED)
    x = table["x"].to_numpy().copy()
    row = 50_123  # in the 9th of the 10 scenes
    x[row] = np.nan
    bad = table.set_column(table.schema.get_field_index("x"), "x", pa.array(x))
    (tmp_path / "in").mkdir()
    path = tmp_path / "in" / "tracks.parquet"
    pq.write_table(bad.replace_schema_metadata(TRACK_SCHEMA.metadata), path)
    code = cli.main(["windows", str(path), "--out", str(tmp_path / "samples")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err == [f"cdstraj windows: error: {path}: column 'x' row {row}: value nan is not finite"]
    assert leftovers(tmp_path) == []


def test_a_full_disk_while_writing_shards_leaves_no_sample_directory(tmp_path, capsys, monkeypatch):
    written = []
    real = dataset.write_shard

    def fill_up(table, path):
        if len(written) == 3:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        written.append(path)
        real(table, path)

    monkeypatch.setattr(dataset, "write_shard", fill_up)
    monkeypatch.setattr(dataset, "PARALLEL_MIN_ROWS", 0)
    code = cli.main(["windows", BUNDLED, "--out", str(tmp_path / "samples")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(written) == 3
    assert len(err) == 1 and err[0].startswith("cdstraj windows: error: ")
    assert err[0].endswith("No space left on device")
    assert leftovers(tmp_path) == []  # the three written shards went with the temporary


def test_a_truncated_file_in_the_middle_of_the_set_writes_no_table(tmp_path, capsys):
    (tmp_path / "in").mkdir()
    files = [tmp_path / "in" / f"trajectories-{i}.txt" for i in range(3)]
    for f in files:
        ngsim_file(f, vehicles=6)
    text = files[1].read_bytes()
    files[1].write_bytes(text[: len(text) // 2 + 7])  # cut inside a row
    code = cli.main(["convert", "ngsim", *map(str, files), "--out", str(tmp_path / "t.parquet")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert str(files[1]) in err[0]
    assert leftovers(tmp_path) == []  # no table, no spilled parts of the first file
    # and the two good files alone convert
    ok = [str(files[0]), str(files[2])]
    assert cli.main(["convert", "ngsim", *ok, "--out", str(tmp_path / "t.parquet")]) == 0
    assert read_tracks(tmp_path / "t.parquet").num_rows == 2 * 6 * 60


def test_sigterm_during_windows_leaves_nothing(tmp_path):
    """SIGTERM mid-way through a windowing on the worker pool: exit 143, no output."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import pyarrow.compute as pc

    table = read_tracks(BUNDLED)
    copies = []
    for i in range(4):  # 238k rows: the worker-pool path
        scene = pc.binary_join_element_wise(table["scene"], pa.scalar(f"_copy{i}"), "")
        copies.append(table.set_column(table.schema.get_field_index("scene"), "scene", scene))
    (tmp_path / "in").mkdir()
    path = tmp_path / "in" / "tracks.parquet"
    pq.write_table(
        pa.concat_tables(copies)
        .sort_by([("scene", "ascending"), ("agent_id", "ascending"), ("frame", "ascending")])
        .replace_schema_metadata(TRACK_SCHEMA.metadata),
        path,
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cdstraj_jax.cli",
            "windows",
            str(path),
            "--out",
            str(tmp_path / "s"),
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while time.time() < deadline and not any(p.name.startswith(".s.") for p in tmp_path.iterdir()):
        time.sleep(0.05)  # wait until the windowing has begun
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "cdstraj windows: terminated"
    assert leftovers(tmp_path) == []
