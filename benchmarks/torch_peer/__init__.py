"""The PyTorch peer of the whole CDSTraj network (``benchmarks/torch_cdstraj.py``).

The network of ``cdstraj_jax.models`` (the same modules, sizes, neighbour compaction, K units
and sampler), written the way the PyTorch models of the STDAN lineage with a diffusion head
(CS-LSTM, STDAN, MID, LED) write it:

* the shared encoder and the decoder are ``nn.LSTM`` (one call over the whole sequence; the
  decoder is fed its condition vector at every step, as CS-LSTM does);
* the context encoder is ``nn.TransformerEncoderLayer`` (pre-norm, tanh-GELU), whose
  ``nn.MultiheadAttention`` is exactly the JAX ``SelfAttention``; the three gated attention
  blocks of STDAN (4 heads of 48 = 192 wide over a 64-wide feature, no output projection)
  are ``nn.Linear`` projections and ``F.scaled_dot_product_attention``, since
  ``nn.MultiheadAttention`` cannot hold them without parameters the network does not have;
* the noise estimator is MID's concat-squash MLP, each layer's gate and bias computed from
  ``concat[e(δ), c]`` at every step (``_hyper_gate``, ``_hyper_bias``);
* the reverse diffusion is a Python ``for`` over the steps under ``torch.inference_mode()``,
  the K units batched into the batch axis (the context repeated K times, as LED does).

It runs eager or with ``torch.compile`` (:meth:`TorchCDSTraj.compile_parts`: the encoders, one
reverse step, the ε-loss and the heads are compiled; the Python loop over the steps calls the
compiled step, as diffusion code compiles its network).

Same network: :func:`load_jax_params` copies the JAX parameters in (``nn.LSTM``'s second bias
``b_hh``, redundant with ``b_ih``, is a zero buffer, not a parameter, so the parameter counts
are equal), and with the JAX model's own noise (:func:`jax_noise`) the outputs agree to float
tolerance (:func:`compare`; ``python benchmarks/torch_cdstraj.py --check``;
``tests/test_torch_peer.py``). The JAX parameters carry only their architecture, so the
functions that need the run's config (sizes, the schedule, the sampler) take it beside them.

Modules: :mod:`.layers` (the schedule maths and the building blocks), :mod:`.network`
(:class:`~torch_peer.network.TorchCDSTraj`), :mod:`.training` (the NLL-stage loss and step,
torch batches), :mod:`.jax_bridge` (copying the JAX parameters and noise in, :func:`compare`),
:mod:`.timing` (the ``--serve`` protocol of ``benchmarks/model_speed.py``). Imported with
``benchmarks/`` on ``sys.path`` (as the scripts there run), as the package ``torch_peer``.
"""
