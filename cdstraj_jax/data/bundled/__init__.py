"""Package data: small simulated track tables, so ``cdstraj demo`` needs no SUMO or download.

Two track tables (:mod:`cdstraj_jax.data.schema`) from the SUMO highway of
:mod:`cdstraj_jax.data.simulate`:

- ``sumo_congested.parquet`` (:data:`SUMO_CONGESTED`, the default): dense traffic queueing at an
  over-capacity merge, with stop-and-go and lane changes; the demo trains on it.
- ``sumo_highway.parquet`` (:data:`SUMO_HIGHWAY`): free-flowing traffic at the default
  scenario; small, used by tests and as SUMO pre-training data.

``README.md`` beside them says how they were made (``benchmarks/make_bundled_data.py``) and
what they hold. Reading them needs only pyarrow.
"""

from __future__ import annotations

from pathlib import Path

from cdstraj_jax.errors import InputError

SUMO_HIGHWAY = "sumo_highway.parquet"
SUMO_CONGESTED = "sumo_congested.parquet"
BUNDLED = (SUMO_CONGESTED, SUMO_HIGHWAY)


def bundled_tracks_path(name: str = SUMO_CONGESTED, *, must_exist: bool = True) -> Path:
    """The path of a bundled track table.

    Args:
        name: one of :data:`BUNDLED` (file names).
        must_exist: raise if the file is missing (a broken install).

    Raises:
        ValueError: ``name`` is not a bundled table.
        InputError: ``must_exist`` and the file is not there.
    """
    if name not in BUNDLED:
        raise ValueError(f"no bundled track table {name!r}; there are {', '.join(BUNDLED)}")
    path = Path(__file__).resolve().parent / name
    if must_exist and not path.is_file():
        raise InputError(
            path,
            "bundled track table missing (reinstall cdstraj-jax, or regenerate it with "
            "benchmarks/make_bundled_data.py)",
        )
    return path
