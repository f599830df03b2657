"""A tiny overfit: the full model (tiny config) learns four samples with Adam.

Stated factors, 300 Adam steps (lr 3e-3) on the training objective (true-mode NLL + maneuver CE
+ ε-loss + 0.04 · neighbour MSE), means over the first and last 10 steps: the true mode's MSE
falls by at least 4× and below 0.05, Ω's neighbour MSE by at least 5×, the maneuver CE by at
least 5×, the NLL by at least 4 nats per point, and the ε-loss by at least a quarter (measured
on jax 0.10.2, AMD EPYC CPU: 15×, 61×, 103×, 5.9 nats, 57 %). The path depends on the CPU:
after 150 steps the true-mode MSE had fallen 110× on an Intel Xeon but only 3.9× on the AMD
EPYC (the NLL objective trades the mean's error against σ on the way), hence 300 steps.
"""

from __future__ import annotations

import jax
import numpy as np
import optax
import pytest

from cdstraj_jax import models
from cdstraj_jax.training import losses
from tests.helpers import TINY, synthetic_batch, train_inputs

STEPS = 300


@pytest.mark.slow
def test_tiny_model_overfits_four_samples():
    x = train_inputs(synthetic_batch(4, seed=3))
    params = models.init(jax.random.key(0), TINY)
    tx = optax.adam(3e-3)
    opt_state = tx.init(params)

    @jax.jit
    def step(params, opt_state, key):
        def objective(p):
            return losses.total_loss(
                models.apply(
                    p, x, key=key, train=True, **models.default_sampling(TINY, train=True)
                ),
                x,
            )

        (_, terms), grads = jax.value_and_grad(objective, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, terms

    history = []
    for i in range(STEPS):
        params, opt_state, terms = step(params, opt_state, jax.random.key(i))
        history.append({k: float(v) for k, v in terms.items()})
    first = {k: np.mean([h[k] for h in history[:10]]) for k in history[0]}
    last = {k: np.mean([h[k] for h in history[-10:]]) for k in history[0]}
    assert all(np.isfinite(v) for h in history for v in h.values())
    # The decoder starts near constant velocity (small first error), so the bar is absolute
    # as well as relative: memorised to a few centimetres² of scaled error.
    assert last["mse"] < 0.05 and last["mse"] < first["mse"] / 4, (first, last)
    assert last["nbr_mse"] < first["nbr_mse"] / 5, (first, last)
    assert last["maneuver_ce"] < first["maneuver_ce"] / 5, (first, last)
    assert last["nll"] < first["nll"] - 4.0, (first, last)
    assert last["eps"] < first["eps"] * 0.75, (first, last)
