"""Atomic file output: nothing half-written is ever left behind.

Everything the library writes goes through :func:`atomic_path` (one file) or :func:`atomic_dir`
(a directory): the output is built under a temporary name in the destination's own directory
and renamed into place only when it is complete, so an error or an interrupt leaves either the
old output or nothing.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _umask() -> int:
    """The process's umask, read without changing it where Linux shows it (setting it to read
    it would race with threads creating files)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(dest: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yields a temporary path beside ``dest``; renames it to ``dest`` on success.

    Args:
        dest: the final file path.
        overwrite: if False, an existing ``dest`` raises ``FileExistsError`` before any work.
    """
    dest = Path(dest)
    if not overwrite and dest.exists():
        raise FileExistsError(f"{dest}: exists; refusing to overwrite")
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp makes it 0600: the output gets what open() would give it under the umask.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(dest: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yields a temporary directory beside ``dest``; moves it to ``dest`` on success.

    Args:
        dest: the final directory.
        overwrite: replace an existing ``dest`` (only once the new one is complete).
    """
    dest = Path(dest)
    if dest.exists() and not overwrite:
        raise FileExistsError(f"{dest}: exists; refusing to overwrite (pass overwrite)")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it 0700
        if dest.exists():
            old = dest.with_name(f".{dest.name}.old")
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old)
        else:
            os.replace(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def check_output_file(dest: str | os.PathLike, *, overwrite: bool) -> Path:
    """Refuses, before any work, a file output that may not or cannot be written.

    Args:
        dest: the file a command will write.
        overwrite: whether an existing ``dest`` may be replaced.

    Raises:
        InputError: ``dest`` is a directory, exists without ``overwrite``, or its nearest
            existing ancestor is not a writable directory.
    """
    from cdstraj_jax.errors import InputError

    dest = Path(dest)
    if dest.is_dir():
        raise InputError(dest, "is a directory; --out names a file")
    if dest.exists() and not overwrite:
        raise InputError(dest, "exists; pass --overwrite to replace it")
    parent = dest.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(dest, f"cannot write here ({parent} is not a writable directory)")
    return dest


def write_json(dest: str | os.PathLike, obj, *, overwrite: bool = True) -> None:
    """Writes ``obj`` as indented JSON, atomically."""
    with atomic_path(dest, overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def sha256_files(paths) -> str:
    """SHA-256 over the bytes of ``paths`` in the given order (a source hash for manifests)."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


LOCK_NAME = ".lock"


@contextlib.contextmanager
def directory_lock(directory: str | os.PathLike, what: str) -> Iterator[Path]:
    """Holds an exclusive advisory lock on ``directory`` (made if missing) for ``what``.

    The lock is ``fcntl.flock`` on ``directory/.lock``, which holds the owner's pid: the kernel
    releases it when the owner exits, however it exits, so a crashed run leaves no stale lock.

    Raises:
        InputError: another process holds it (named by its pid).
    """
    from cdstraj_jax.errors import InputError

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise InputError(
                directory, f"in use by another {what} (pid {holder}); wait for it or use another"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield directory
    finally:
        os.close(fd)  # releases the lock
