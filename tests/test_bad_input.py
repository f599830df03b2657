"""Bad input, reader by reader and command by command, from one table of cases.

Each case writes its inputs into a fresh directory and runs the CLI. A refused case must exit
with its status, print exactly one stderr line holding every expected piece, and leave the
directory as it found it (no output, no hidden temporary, an old output untouched). A repaired
case must exit 0 with one warning line. Adding a case is one entry in ``REFUSED`` or
``REPAIRED``.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from cdstraj_jax.cli import main
from cdstraj_jax.data.formats.ngsim import COLUMNS as NGSIM_COLUMNS
from cdstraj_jax.data.schema import write_tracks
from tests.conftest import COMMONROAD_NGSIM, REPO, tiny_tracks

FT = 0.3048
FEET = ("--units", "ft")


@dataclasses.dataclass(frozen=True)
class Case:
    """One bad input: ``make(dir)`` writes the inputs and returns the CLI arguments."""

    name: str
    make: Callable[[Path], list[str]]
    expect: tuple[str, ...]
    code: int = 2
    needs: str | None = None  # a module the case needs, or "shared" for ../shared/data


# --- inputs -------------------------------------------------------------------------------


def traffic(n_agents=30, n_frames=60, *, speed=(8.0, 25.0), scale=1.0, seed=0):
    """Rows ``(id, frame, x, y)`` of agents in five lanes at 10 Hz, lengths times ``scale``."""
    rng = np.random.default_rng(seed)
    rows = []
    for a in range(n_agents):
        v = rng.uniform(*speed)
        for f in range(n_frames):
            rows.append((a, f, scale * (10.0 * a + v * f * 0.1), scale * 3.7 * (a % 5)))
    return rows


def tracks_csv(d: Path, rows, *, sizes=None, name="t.csv", tail: str = "\n") -> Path:
    """A ``tracks`` CSV with columns id, frame, x, y (and length, width)."""
    header = "id,frame,x,y" + (",length,width" if sizes else "")
    lines = [header]
    for r in rows:
        extra = f",{sizes[0]},{sizes[1]}" if sizes else ""
        lines.append(f"{r[0]},{r[1]},{r[2]:.3f},{r[3]:.3f}{extra}")
    path = d / name
    path.write_text("\n".join(lines) + tail)
    return path


def convert(fmt: str, path, *extra) -> list[str]:
    out = Path(path).parent / "out.parquet"
    return ["convert", fmt, str(path), "--out", str(out), *extra]


def tracks_case(d, rows, *, sizes=None, tail="\n", cut=None, extra=("--hz", "10")):
    path = tracks_csv(d, rows, sizes=sizes, tail=tail)
    if cut is not None:
        path.write_bytes(path.read_bytes()[:cut])
    return convert("tracks", path, *extra)


def cut_after_last_comma(d):
    path = tracks_csv(d, traffic(3, 20), sizes=(4.5, 1.8))
    text = path.read_bytes().rstrip(b"\n")
    path.write_bytes(text[: text.rindex(b",") + 1])
    return convert("tracks", path, "--hz", "10")


def random_bytes(d: Path, name="r.txt") -> Path:
    path = d / name
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    return path


def empty(d: Path, name: str) -> Path:
    path = d / name
    path.write_bytes(b"")
    return path


def highd_random(d: Path) -> Path:
    """A highD recording whose three files are random bytes; returns its tracks file."""
    for kind in ("recordingMeta", "tracksMeta", "tracks"):
        random_bytes(d, f"01_{kind}.csv")
    return d / "01_tracks.csv"


def ngsim_text(d: Path, *, rows_changed=None, drop_last_fields=0, name="n.txt") -> Path:
    """A small NGSIM file (feet, 10 Hz); ``rows_changed(rows)`` may edit the rows."""
    rows = []
    for v in range(1, 4):
        for f in range(40):
            row = np.zeros(len(NGSIM_COLUMNS))
            row[:4] = (v, 100 + f, 40, 1118846000000 + 100 * (100 + f))
            row[4:6] = (6.0 + 12.0 * v, 40.0 * v + 44.0 * f * 0.1)
            row[8:11] = (15.0, 6.0, 2)
            row[11] = 44.0
            row[13] = v
            rows.append(row)
    rows = np.asarray(rows)
    if rows_changed is not None:
        rows = rows_changed(rows)
    lines = [" ".join(f"{x:.3f}" for x in r) for r in rows]
    if drop_last_fields:
        lines[-1] = " ".join(lines[-1].split()[:-drop_last_fields])
    path = d / name
    path.write_text("\n".join(lines) + "\n")
    return path


def ngsim_duplicate(d: Path, *, differ: bool) -> Path:
    """An NGSIM file with row 6 repeated (its Local_X changed by a foot if ``differ``)."""

    def duplicate(rows):
        dup = rows[5].copy()
        dup[4] += float(differ)
        return np.insert(rows, 6, dup, axis=0)

    return ngsim_text(d, rows_changed=duplicate)


def fcd(d: Path, *, scale=1.0, truncate=False, name="run.xml") -> Path:
    """SUMO FCD XML of five vehicles in three lanes at 10 Hz; positions and speeds times
    ``scale`` (3.28 for a file in feet)."""
    out = ['<?xml version="1.0" encoding="UTF-8"?>', "<fcd-export>"]
    for step in range(60):
        out.append(f'    <timestep time="{step * 0.1:.2f}">')
        for v in range(5):
            speed = 20.0 + v
            x, y = scale * (15.0 * v + speed * step * 0.1), scale * -3.2 * (v % 3)
            out.append(
                f'        <vehicle id="v{v}" x="{x:.2f}" y="{y:.2f}" angle="90.00" '
                f'type="DEFAULT_VEHTYPE" speed="{scale * speed:.2f}" pos="{x:.2f}" '
                f'lane="e1_{v % 3}" slope="0.00"/>'
            )
        out.append("    </timestep>")
    out.append("</fcd-export>")
    text = "\n".join(out) + "\n"
    path = d / name
    path.write_text(text[: len(text) // 2] if truncate else text)
    return path


def commonroad_without(d: Path, element: str) -> Path:
    """A real US-101 scenario whose first obstacle's initial state lacks ``element``."""
    src = sorted((COMMONROAD_NGSIM / "us101").glob("*.xml"))[0].read_text()
    i = src.index("<initialState>")
    j = src.index("</initialState>", i)
    block = re.sub(rf"<{element}>.*?</{element}>", "", src[i:j], flags=re.S)
    path = d / "scenario.xml"
    path.write_text(src[:i] + block + src[j:])
    return path


def a_track_table(d: Path) -> Path:
    path = d / "tracks.parquet"
    write_tracks(tiny_tracks(2), path)
    return path


def windows(d, *extra) -> list[str]:
    return ["windows", str(a_track_table(d)), "--out", str(d / "samples"), *extra]


def train(d, *extra, config=REPO / "configs" / "demo.py") -> list[str]:
    run = ["train", "--workdir", str(d / "run"), "--data", str(d / "samples")]
    return [*run, "--config", str(config), *extra]


def existing(d: Path, name: str, *, directory=False) -> Path:
    path = d / name
    if directory:
        path.mkdir()
        (path / "old.png").write_bytes(b"old")
    else:
        path.write_bytes(b"old")
    return path


def convert_onto(d: Path, out: Path) -> list[str]:
    return [*convert("tracks", tracks_csv(d, traffic()), "--hz", "10")[:-2], "--out", str(out)]


def bad_config(d: Path) -> list[str]:
    cfg = d / "cfg.py"
    cfg.write_text("def get_config(:\n    pass\n")
    return train(d, config=cfg)


def foreign_demo_dir(d: Path) -> list[str]:
    work = d / "demo"
    work.mkdir()
    (work / "results.json").write_text("{}")
    (work / "my-notes.txt").write_text("not the demo's")
    return ["demo", "--workdir", str(work), "--overwrite"]


# --- the table ----------------------------------------------------------------------------

REFUSED = [
    # tracks: units, truncation, binary, values
    Case("tracks-feet-without-sizes", lambda d: tracks_case(d, traffic(scale=1 / FT)),
         ("t.csv", "99th-percentile speed", "feet?")),
    Case("tracks-feet-sizes", lambda d: tracks_case(d, traffic(), sizes=(15.0, 6.0)),
         ("t.csv", "column 'width'/'length'", "feet?")),
    Case("tracks-metres-read-as-feet",
         lambda d: tracks_case(d, traffic(), sizes=(4.5, 1.8), extra=("--hz", "10", *FEET)),
         ("t.csv", "implausibly small", "drop --units ft")),
    Case("tracks-cut-after-a-delimiter", cut_after_last_comma,
         ("t.csv", "line 61", "ends inside this row", "truncated")),
    Case("tracks-cut-mid-row", lambda d: tracks_case(d, traffic(3, 20), sizes=(4.5, 1.8), cut=-12),
         ("t.csv", "line 61", "fields, expected 6")),
    Case("tracks-random-bytes", lambda d: convert("tracks", random_bytes(d), "--hz", "10"),
         ("r.txt", "not a text file")),
    Case("tracks-nan", lambda d: tracks_case(d, [(0, 0, 0.0, 0.0), (0, 1, float("nan"), 0.0)]),
         ("t.csv", "column 'x' line 3")),
    Case("tracks-duplicate-frame", lambda d: tracks_case(d, [(0, 0, 0.0, 0.0), (0, 0, 1.0, 0.0)]),
         ("t.csv", "line 2 and line 3", "agent '0'")),
    Case("tracks-empty", lambda d: convert("tracks", empty(d, "e.csv"), "--hz", "10"),
         ("e.csv", "file is empty")),
    Case("tracks-header-only", lambda d: tracks_case(d, []), ("t.csv", "no data rows")),
    Case("tracks-speed-over-90", lambda d: tracks_case(d, traffic(2, 10, speed=(120.0, 121.0))),
         ("t.csv", "m/s exceeds 90")),
    # ngsim
    Case("ngsim-random-bytes", lambda d: convert("ngsim", random_bytes(d)),
         ("r.txt", "not a text file")),
    Case("ngsim-cut-mid-row", lambda d: convert("ngsim", ngsim_text(d, drop_last_fields=5)),
         ("n.txt", "line 120")),
    Case("ngsim-duplicates-that-differ",
         lambda d: convert("ngsim", ngsim_duplicate(d, differ=True)),
         ("n.txt", "Vehicle_ID 1", "Frame_ID 105", "differs")),
    # highd
    Case("highd-random-bytes", lambda d: convert("highd", highd_random(d)),
         ("01_recordingMeta.csv", "not a text file")),
    # sumo
    Case("sumo-fcd-in-feet", lambda d: convert("sumo", fcd(d, scale=1 / FT)),
         ("run.xml", "99th-percentile speed")),
    Case("sumo-truncated-xml", lambda d: convert("sumo", fcd(d, truncate=True)),
         ("run.xml", "truncated or malformed XML")),
    Case("sumo-random-bytes", lambda d: convert("sumo", random_bytes(d, "r.xml")),
         ("r.xml", "XML")),
    # commonroad
    Case("commonroad-no-orientation",
         lambda d: convert("commonroad", commonroad_without(d, "orientation"), "--workers", "1"),
         ("scenario.xml", "time_step 0", "no finite 'orientation'"), needs="shared"),
    Case("commonroad-random-bytes",
         lambda d: convert("commonroad", random_bytes(d, "r.xml"), "--workers", "1"),
         ("r.xml", "not a readable CommonRoad scenario"), needs="commonroad"),
    # an existing output is replaced only with --overwrite
    Case("convert-existing-out", lambda d: convert_onto(d, existing(d, "out.parquet")),
         ("out.parquet", "exists; pass --overwrite")),
    Case("windows-existing-out", lambda d: (existing(d, "samples", directory=True), windows(d))[1],
         ("samples", "exists; pass --overwrite")),
    Case("predict-existing-out",
         lambda d: ["predict", "--workdir", str(d), "--data", str(d),
                    "--out", str(existing(d, "p.parquet"))],
         ("p.parquet", "exists; pass --overwrite")),
    Case("predict-out-a-directory",
         lambda d: ["predict", "--workdir", str(d), "--data", str(d),
                    "--out", str(existing(d, "p", directory=True)), "--overwrite"],
         ("p", "is a directory")),
    Case("convert-out-a-directory",
         lambda d: [*convert_onto(d, existing(d, "o", directory=True)), "--overwrite"],
         ("o", "is a directory")),
    Case("plot-existing-figures",
         lambda d: ["plot", "--workdir", str(d), "--data", str(d),
                    "--out", str(existing(d, "fig", directory=True))],
         ("fig", "holds figures already")),
    Case("demo-overwrite-of-a-foreign-directory", foreign_demo_dir,
         ("demo", "'my-notes.txt'", "not a demo output")),
    # config values, before any data is read
    Case("windows-unknown-key", lambda d: windows(d, "--set", "data.nope=1"),
         ("config key 'data.nope' does not exist",)),
    Case("windows-hist-len-0", lambda d: windows(d, "--set", "data.hist_len=0"),
         ("data.hist_len", "0")),
    Case("train-batch-size-0", lambda d: train(d, "--set", "train.batch_size=0"),
         ("train.batch_size", "0")),
    Case("train-nan-learning-rate", lambda d: train(d, "--set", "train.learning_rate=nan"),
         ("train.learning_rate", "nan")),
    Case("train-negative-epochs", lambda d: train(d, "--set", "train.mse_epochs=-1"),
         ("train.mse_epochs", "-1")),
    Case("train-config-syntax-error", bad_config, ("cfg.py", "line 1")),
    # runs and samples that are not what they claim
    Case("evaluate-not-samples",
         lambda d: ["evaluate", "--workdir", str(d),
                    "--data", str(existing(d, "s", directory=True))],
         ("s", "not a sample directory")),
    Case("inspect-random-file", lambda d: ["inspect", str(random_bytes(d, "r.parquet"))],
         ("r.parquet",)),
]  # fmt: skip

REPAIRED = [
    Case("commonroad-no-initial-velocity",
         lambda d: convert("commonroad", commonroad_without(d, "velocity"), "--workers", "1"),
         ("scenario.xml", "1 state(s) of 1 obstacle(s) have no 'velocity'", "positions"),
         code=0, needs="shared"),
    Case("tracks-no-final-newline", lambda d: tracks_case(d, traffic(3, 20), tail=""),
         ("t.csv", "line 61", "no final newline"), code=0),
    Case("ngsim-exact-duplicate", lambda d: convert("ngsim", ngsim_duplicate(d, differ=False)),
         ("n.txt", "dropped 1 exact duplicate row"), code=0),
]  # fmt: skip


def _skip_unless_available(case: Case) -> None:
    if case.needs == "shared":
        if not COMMONROAD_NGSIM.is_dir():
            pytest.skip(f"real data not present at {COMMONROAD_NGSIM}")
        pytest.importorskip("commonroad")
    elif case.needs:
        pytest.importorskip(case.needs)


def _snapshot(d: Path) -> dict[str, bytes | None]:
    return {os.path.relpath(p, d): (p.read_bytes() if p.is_file() else None) for p in d.rglob("*")}


@pytest.mark.parametrize("case", REFUSED, ids=lambda c: c.name)
def test_bad_input_is_one_line_and_changes_nothing(case, tmp_path, capsys):
    _skip_unless_available(case)
    argv = case.make(tmp_path)
    before = _snapshot(tmp_path)
    capsys.readouterr()
    assert main(argv) == case.code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"cdstraj {argv[0]}: error: "), err[0]
    for piece in case.expect:
        assert piece in err[0], (piece, err[0])
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("case", REPAIRED, ids=lambda c: c.name)
def test_repaired_input_is_one_warning_and_converts(case, tmp_path, capsys, caplog):
    _skip_unless_available(case)
    argv = case.make(tmp_path)
    capsys.readouterr()
    with caplog.at_level("WARNING"):
        assert main(argv) == case.code
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1, warnings
    for piece in case.expect:
        assert piece in warnings[0], (piece, warnings[0])
    assert (tmp_path / "out.parquet").exists()


def test_the_table_names_each_case_once():
    names = [c.name for c in REFUSED + REPAIRED]
    assert len(names) == len(set(names))
