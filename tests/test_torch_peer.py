"""The PyTorch peer of benchmarks/model_speed.py is the same network as the JAX model.

With a tiny config: equal parameter counts, and with the JAX parameters copied in and the JAX
model's own noise, equal outputs (the six modes, the neighbours' predictions and spreads), an
equal NLL-stage loss and equal gradients, to float tolerance. Skipped without torch (an
optional benchmark dependency: ``pip install torch==2.13.0``).
"""

from __future__ import annotations

import dataclasses

import jax
import pytest

from cdstraj_jax.models import cdstraj
from tests.helpers import TINY, load_script, synthetic_batch

torch = pytest.importorskip("torch")
torch_cdstraj = load_script("torch_cdstraj")


@pytest.mark.parametrize("increments", [False, True])
def test_same_network_same_outputs(increments):
    cfg = dataclasses.replace(
        TINY, model=dataclasses.replace(TINY.model, residual_increments=increments)
    )
    params = cdstraj.init(jax.random.key(0), cfg)
    batch = synthetic_batch(5, h=cfg.data.hist_len, f=cfg.data.fut_len)
    res = torch_cdstraj.compare(cfg, params, batch, jax.random.key(1), method="ddpm", steps=None)
    assert res["params_torch"] == res["params_jax"] == cdstraj.param_count(params)
    assert res["nbr_pred_mask_equal"]
    for name in ("mode_log_probs", "mu", "sigma", "rho", "nbr_pred", "nbr_spread", "loss"):
        assert res[name]["max_abs"] <= 1e-5 * max(1.0, res[name]["max_ref"]), (name, res[name])
    assert res["grads"]["max_abs"] <= 1e-5 * max(1.0, res["grads"]["max_ref"]), res["grads"]
