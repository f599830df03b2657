"""One `cdstraj train` per workdir: a second is refused while the first runs; no stale lock."""

import os
import signal
import subprocess
import sys
import time

import pytest

from cdstraj_jax import cli
from cdstraj_jax.config import Config
from cdstraj_jax.errors import InputError
from cdstraj_jax.io import LOCK_NAME, directory_lock
from cdstraj_jax.training.loop import train


def test_a_second_train_on_a_locked_workdir_is_refused(tmp_path, capsys):
    with directory_lock(tmp_path / "run", "cdstraj train"):
        with pytest.raises(
            InputError, match=rf"in use by another cdstraj train \(pid {os.getpid()}\)"
        ):
            train(Config(), tmp_path / "run", tmp_path / "no-data")
        code = cli.main(
            [
                "train",
                "--config",
                "configs/demo.py",
                "--workdir",
                str(tmp_path / "run"),
                "--data",
                str(tmp_path),
            ]
        )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "in use by another cdstraj train" in err[0]


def test_a_failed_train_leaves_no_new_workdir(tmp_path):
    with pytest.raises(InputError, match="not a sample directory"):
        train(Config(), tmp_path / "fresh", tmp_path / "no-data")
    assert not (tmp_path / "fresh").exists()
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine")
    with pytest.raises(InputError):
        train(Config(), tmp_path / "kept", tmp_path / "no-data")
    assert sorted(p.name for p in (tmp_path / "kept").iterdir()) == [LOCK_NAME, "notes.txt"]


def test_the_lock_of_a_killed_process_is_free(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from cdstraj_jax.io import directory_lock\n"
            "with directory_lock(sys.argv[1], 'test'):\n"
            "    print('locked', flush=True)\n"
            "    time.sleep(120)\n",
            str(tmp_path / "run"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(InputError, match=f"pid {holder.pid}"):
        with directory_lock(tmp_path / "run", "test"):
            pass
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=30)
    deadline = time.time() + 10
    with directory_lock(tmp_path / "run", "test"):  # the kernel released it
        assert (tmp_path / "run" / LOCK_NAME).read_text().strip() == str(os.getpid())
    assert time.time() < deadline
