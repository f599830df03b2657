"""Only the architecture is static in training: both stages, another seed, diffusion schedule,
learning rate or loss weight reuse the compiled train step (issue #31, "Done when")."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from cdstraj_jax.data.dataset import write_samples
from tests.conftest import REPO, tiny_tracks
from tests.helpers import DATA_CFG

# A fresh process, so that nothing this session compiled is in memory, and without the
# session's persistent compilation cache, so that the first run's compiles are cold. XLA's
# backend compile time is measured by jax.monitoring's duration event, not by wall time.
RUNS = textwrap.dedent(
    """
    import json, sys
    sys.path.insert(0, {repo!r})
    from jax import monitoring

    EVENT = "/jax/core/compile/backend_compile_duration"
    compiles = []
    monitoring.register_event_duration_secs_listener(
        lambda event, seconds, **kw: compiles.append(seconds) if event == EVENT else None
    )
    from cdstraj_jax.config import override
    from cdstraj_jax.training import loop
    from tests.helpers import CFG

    base = override(CFG, ["train.tensorboard=false", "train.checkpoint_every_steps=10000"])
    runs = {{
        "seed0": base,
        # each later run has another seed too, so a seed alone needs no run of its own
        "schedule": override(base, ["train.seed=2", "diffusion.beta_end=0.03"]),
        "optimizer": override(
            base,
            [
                "train.seed=3",
                "train.learning_rate=0.003",
                "train.warmup_steps=5",
                "train.grad_clip_norm=0.5",
                "train.eps_weight=0.5",
                "train.nbr_weight=0.1",
            ],
        ),
    }}
    out = {{}}
    for name, cfg in runs.items():
        n, traces = len(compiles), loop.TRACE_COUNTS["train_step"]
        summary = loop.train(cfg, {root!r} + "/" + name, {samples!r}, progress=False)
        assert summary["status"] == "done", summary
        out[name] = {{
            "compile_s": sum(compiles[n:]),
            "compiles": len(compiles) - n,
            "traces": loop.TRACE_COUNTS["train_step"] - traces,
        }}
    print(json.dumps(out))
    """
)


@pytest.mark.slow
def test_a_second_seed_schedule_or_learning_rate_reuses_the_compiled_step(tmp_path):
    samples = tmp_path / "samples"
    write_samples(tiny_tracks(), samples, DATA_CFG)
    code = RUNS.format(repo=str(REPO), root=str(tmp_path), samples=str(samples))
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=1200,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    first = out["seed0"]
    assert first["traces"] == 1 and first["compile_s"] > 0  # one step for both stages
    for name in ("schedule", "optimizer"):
        again = out[name]
        assert again["traces"] == 0, (name, out)
        assert again["compile_s"] < 0.2 * first["compile_s"], (name, out)
