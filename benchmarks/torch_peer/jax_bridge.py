"""The peer and the JAX model side by side: the JAX parameters and noise copied into the peer,
and :func:`compare` of their outputs, loss and gradients."""

from __future__ import annotations

import numpy as np

from torch_peer._torch import torch
from torch_peer.network import TorchCDSTraj
from torch_peer.training import nll_stage_loss, param_count, to_torch_batch


def jax_flat_params(params) -> dict[str, np.ndarray]:
    """A JAX ``Params`` as ``{"a.b.0.kernel": array}`` (NumPy)."""
    import jax

    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params.state)[0]:
        names = []
        for p in path:
            name = getattr(p, "key", getattr(p, "idx", getattr(p, "name", None)))
            names.append(str(name))
        if names and names[-1] == "value":
            names = names[:-1]
        flat[".".join(names)] = np.asarray(leaf)
    return flat


def load_jax_params(model: TorchCDSTraj, flat: dict[str, np.ndarray]) -> None:
    """Copy the JAX parameters (:func:`jax_flat_params`) into ``model``; every parameter of
    ``model`` and every JAX array is used exactly once."""
    used = set()

    def get(name):
        used.add(name)
        return torch.from_numpy(np.array(flat[name], copy=True))

    def linear(mod, prefix, bias=True):
        mod.weight.data.copy_(get(f"{prefix}.kernel").T)
        if bias:
            mod.bias.data.copy_(get(f"{prefix}.bias"))

    def lstm(mod, prefix):
        mod.weight_ih_l0.data.copy_(get(f"{prefix}.input.kernel").T)
        mod.bias_ih_l0.data.copy_(get(f"{prefix}.input.bias"))
        mod.weight_hh_l0.data.copy_(get(f"{prefix}.recurrent.kernel").T)

    def norm(mod, prefix):
        mod.weight.data.copy_(get(f"{prefix}.scale"))
        mod.bias.data.copy_(get(f"{prefix}.bias"))

    def gated(mod, prefix):
        for n in ("q", "k", "v"):
            linear(getattr(mod, n), f"{prefix}.{n}")
        linear(mod.gate_value, f"{prefix}.gate.value")
        linear(mod.gate_gate, f"{prefix}.gate.gate")
        norm(mod.norm, f"{prefix}.norm")

    with torch.no_grad():
        linear(model.embed, "temporal.embed")
        lstm(model.enc_lstm.lstm, "temporal.lstm")
        gated(model.spatial, "spatial.attn")
        gated(model.st_fusion, "st_fusion.attn")
        ctx = model.context
        linear(ctx.token, "context.token")
        ctx.target_embed.data.copy_(get("context.target_embed"))
        for i, layer in enumerate(ctx.layers):
            p = f"context.layers.{i}"
            w = [get(f"{p}.attn.{n}.kernel").T for n in "qkv"]
            layer.self_attn.in_proj_weight.data.copy_(torch.cat(w, dim=0))
            layer.self_attn.in_proj_bias.data.copy_(
                torch.cat([get(f"{p}.attn.{n}.bias") for n in "qkv"])
            )
            linear(layer.self_attn.out_proj, f"{p}.attn.o")
            linear(layer.linear1, f"{p}.ffn1")
            linear(layer.linear2, f"{p}.ffn2")
            norm(layer.norm1, f"{p}.norm1")
            norm(layer.norm2, f"{p}.norm2")
        norm(ctx.norm, "context.norm")
        for i, layer in enumerate(model.denoiser.layers):
            p = f"denoiser.layers.{i}"
            linear(layer._layer, f"{p}.main")
            gate = torch.cat([get(f"{p}.gate_time.kernel"), get(f"{p}.gate_ctx.kernel")], dim=0)
            layer._hyper_gate.weight.data.copy_(gate.T)
            layer._hyper_gate.bias.data.copy_(get(f"{p}.gate_ctx.bias"))
            bias = torch.cat([get(f"{p}.bias_time.kernel"), get(f"{p}.bias_ctx.kernel")], dim=0)
            layer._hyper_bias.weight.data.copy_(bias.T)
        for n in ("phi1", "phi2", "rho1", "rho2"):
            linear(getattr(model.omega, n), f"omega.{n}")
        linear(model.conf_in, "conf_in")
        linear(model.conf_out, "conf_out")
        gated(model.conf_fusion, "conf_fusion")
        linear(model.lat, "decoder.heads.lat")
        linear(model.lon, "decoder.heads.lon")
        lstm(model.dec_lstm, "decoder.traj.lstm")
        linear(model.dec_out, "decoder.traj.out")
    unused = set(flat) - used
    if unused:
        raise ValueError(f"JAX parameters not copied: {sorted(unused)}")


def jax_noise(
    cfg,
    batch: dict,
    key,
    *,
    train: bool,
    num_units: int,
    sampler,
) -> dict:
    """The noise the JAX model of ``cfg`` draws for ``(batch, key)`` under ``sampler`` (a
    ``diffusion`` sampler value), as torch tensors.

    The derivation of ``CDSTraj.diffuse`` and ``diffusion.sample``: ``key → (key_eps,
    key_units)``; one key per sample, folded with each diffused neighbour's id; each split into
    ``(key_init, key_steps)``, ``x_T = N(key_init, [K, F, 2])`` and one key per reverse step for
    its ``z``; in training ``key_eps → (key_t, key_ε)`` gives the ε-loss's steps and noise.
    """
    import jax
    import jax.numpy as jnp

    from cdstraj_jax.models import cdstraj
    from cdstraj_jax.models.network import Architecture, _inputs

    arch = Architecture.of(cfg)
    dc, f = cfg.diffusion, cfg.data.fut_len
    timesteps, _ = sampler.timesteps(dc.num_steps)

    @jax.jit
    def all_draws(batch, key):
        x = _inputs(batch, arch, train=False)
        m_sel = min(dc.max_neighbours, x["nbr_valid"].shape[1])
        ids = x["nbr_id"][:, :m_sel]
        b = ids.shape[0]
        key_eps, key_units = jax.random.split(key)
        sample_keys = jax.random.split(key_units, b)
        keys = jax.vmap(lambda k, i: jax.vmap(lambda j: jax.random.fold_in(k, j))(i))(
            sample_keys, ids.astype(jnp.uint32)
        )

        def draws(k):
            k_init, k_steps = jax.random.split(k)
            x_t = jax.random.normal(k_init, (num_units, f, 2))
            z = jax.vmap(lambda s: jax.random.normal(s, (num_units, f, 2)))(
                jax.random.split(k_steps, len(timesteps))
            )
            return x_t, z

        x_t, z = jax.vmap(jax.vmap(draws))(keys)  # [B, M, K, F, 2], [B, M, S, K, F, 2]
        key_t, key_e = jax.random.split(key_eps)
        t = jax.random.randint(key_t, (b * m_sel,), 0, dc.num_steps, dtype=jnp.int32)
        e = jax.random.normal(key_e, (b * m_sel, f, 2))
        return x_t, z, t, e

    x_t, z, t, e = all_draws(cdstraj.model_inputs(batch, train=False), key)
    out = {
        "x_T": torch.from_numpy(np.asarray(x_t)),
        "z": torch.from_numpy(np.ascontiguousarray(np.moveaxis(np.asarray(z), 2, 0))),
    }
    if not sampler.stochastic:
        out["z"] = None
    if train:
        out["eps_t"] = torch.from_numpy(np.asarray(t).astype(np.int64))
        out["eps_noise"] = torch.from_numpy(np.asarray(e))
    return out


def compare(
    cfg,
    params,
    batch: dict,
    key,
    *,
    method=None,
    steps=None,
    num_units=None,
    grads: bool = True,
    jitter: float = 0.01,
) -> dict:
    """Run the JAX model of ``(cfg, params)`` and its peer (the JAX weights copied in, the JAX
    noise) on ``batch``.

    Inference samples with ``method`` (``None``: ``diffusion.sampler``) over ``steps`` steps
    (``None``: ``diffusion.sampler_steps``), the config's η and spacing, and ``num_units``
    units (``None``: ``diffusion.num_units``); training with the config's own sampling.

    Returns the parameter counts and, per output (inference: the six modes' probabilities and
    Gaussians, the neighbours' predictions and spreads; training: the NLL-stage loss and, with
    ``grads``, every parameter's gradient), the largest absolute difference and the largest
    value it is measured against. ``jitter``: every parameter gets ``jitter · N(0, 1)`` added
    first (see below).
    """
    import jax
    import jax.numpy as jnp
    from train_step import config_sampler

    from cdstraj_jax.models import cdstraj
    from cdstraj_jax.training import loop

    dc = cfg.diffusion
    if jitter:
        # The initial biases are 0, and the target sits at its own frame's origin at t0, so
        # the embedding's LeakyReLU sees exactly 0 there: JAX's derivative at 0 is 1, torch's
        # is the slope. Jittered parameters (as trained ones are) have no such ties.
        @jax.jit
        def jittered(p):
            leaves, tree = jax.tree.flatten(p)
            keys = jax.random.split(jax.random.key(12345), len(leaves))
            noisy = [
                x + jitter * jax.random.normal(k, x.shape, x.dtype)
                for x, k in zip(leaves, keys, strict=True)
            ]
            return jax.tree.unflatten(tree, noisy)

        params = jittered(params)
    method = dc.sampler if method is None else method
    steps = dc.sampler_steps if steps is None else steps
    k = dc.num_units if num_units is None else num_units
    model = TorchCDSTraj(cfg)
    load_jax_params(model, jax_flat_params(params))
    tb = to_torch_batch(batch)
    res = {"params_jax": cdstraj.param_count(params), "params_torch": param_count(model)}

    def diff(name, a, b):
        a, b = np.asarray(a, np.float64), b.detach().numpy().astype(np.float64)
        res[name] = {"max_abs": float(np.max(np.abs(a - b))), "max_ref": float(np.max(np.abs(a)))}

    schedule = cdstraj.default_schedule(cfg)
    sampler = config_sampler(cfg, method, steps)
    jo = cdstraj.predict(params, batch, key, schedule=schedule, sampler=sampler, num_units=k)
    noise = jax_noise(cfg, batch, key, train=False, num_units=k, sampler=sampler)
    with torch.inference_mode():
        to = model(tb, train=False, num_units=k, method=method, steps=steps, noise=noise)
    for name in ("mode_log_probs", "mu", "sigma", "rho", "nbr_pred", "nbr_spread"):
        diff(name, getattr(jo, name), to[name])
    res["nbr_pred_mask_equal"] = bool(
        np.array_equal(np.asarray(jo.nbr_pred_mask), to["nbr_pred_mask"].numpy())
    )

    # The NLL-stage loss and its gradient (training path: train_units, the config's sampler).
    loss_fn = loop.make_loss_fn(cfg, "nll")
    jb = cdstraj.model_inputs(batch, train=True)
    jb.update({kk: jnp.asarray(batch[kk]) for kk in cdstraj.LOSS_KEYS})
    jb.setdefault("sample_mask", jnp.ones(len(batch["hist"]), bool))

    training = cdstraj.default_sampling(cfg, train=True)

    def objective(p):
        return loss_fn(cdstraj.apply(p, jb, key=key, train=True, **training), jb)[0]

    jloss, jgrad = jax.jit(jax.value_and_grad(objective))(params)
    tnoise = jax_noise(
        cfg,
        batch,
        key,
        train=True,
        num_units=training["num_units"],
        sampler=training["sampler"],
    )
    tout = model(tb, train=True, noise=tnoise)
    tloss = nll_stage_loss(cfg, tout, tb)
    diff("loss", jloss, tloss)
    if grads:
        tloss.backward()
        shadow = TorchCDSTraj(cfg)
        load_jax_params(shadow, jax_flat_params(jgrad))
        worst = {"max_abs": 0.0, "max_ref": 0.0, "worst_param": None}
        for (name, p), (_, g) in zip(
            model.named_parameters(), shadow.named_parameters(), strict=True
        ):
            d = float((p.grad - g).abs().max()) if p.grad is not None else float(g.abs().max())
            worst["max_ref"] = max(worst["max_ref"], float(g.abs().max()))
            if d > worst["max_abs"]:
                worst.update(max_abs=d, worst_param=name)
        res["grads"] = worst
    return res
