"""The results experiments: plan, data, training, scoring and the Markdown tables.

``python benchmarks/reproduce_ngsim.py`` runs them (:mod:`cdstraj_jax.experiments.cli`). This
is the package's top layer: it uses :mod:`cdstraj_jax.data`, :mod:`cdstraj_jax.training` and
:mod:`cdstraj_jax.evaluation`, and nothing in the library imports it. It reads the checkout's
``configs/`` and the shared CommonRoad scenes, so it runs from a source checkout.

Modules, in the order a run goes through them:

- :mod:`~cdstraj_jax.experiments.plan`: the data sets, the named runs of an invocation
  (``F-s0``, ``A-s0``, ``sumo-s1``, ``sumo-refit-s2``, the seed ensembles) and their configs.
- :mod:`~cdstraj_jax.experiments.data`: conversion and windowing, cached and locked per output
  folder (the data set, its refit windows, the SUMO pre-training windows).
- :mod:`~cdstraj_jax.experiments.runs`: train (or resume), score and record each run and
  ensemble.
- :mod:`~cdstraj_jax.experiments.scores`: the records and per-window error files runs leave.
- :mod:`~cdstraj_jax.experiments.stats`: seed means and paired, vehicle-clustered bootstraps.
- :mod:`~cdstraj_jax.experiments.drift`: what the runs' configs differ in from today's.
- :mod:`~cdstraj_jax.experiments.tables` and :mod:`~cdstraj_jax.experiments.render`: the
  Markdown tables, and their generated block in ``docs/results.md``.
- :mod:`~cdstraj_jax.experiments.folds` and :mod:`~cdstraj_jax.experiments.pooled`: K-fold
  cross-validation by scene (``--folds K``): the folds' windows and runs, then their per-window
  errors pooled, with intervals, and its own block.
- :mod:`~cdstraj_jax.experiments.cli`: the command line.
"""
