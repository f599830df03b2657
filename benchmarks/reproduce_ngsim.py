"""The results tables on real data, one command: convert → windows → train → evaluate → docs.

The code is the package :mod:`cdstraj_jax.experiments`; ``--help`` and
:mod:`cdstraj_jax.experiments.cli` say what it runs.
"""

from cdstraj_jax.experiments.cli import main

if __name__ == "__main__":
    main()
