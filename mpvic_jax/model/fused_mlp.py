"""The ensemble MLP's forward pass, and a whole TS-inf rollout, as one GPU kernel (Pallas on
Triton), for planning.

XLA runs each layer of ``layers.EnsembleMLP`` as its own matmul followed by a separate bias +
SiLU kernel. A CEM plan is a chain of small dependent forward passes (simulation preset: 10
iterations x 5 horizon steps of 800 rows per member), so a plan is hundreds of small kernels
(``benchmarks/cem_latency.py --profile``), and at exploration batch sizes those bias + SiLU
kernels' round trips through GPU memory cost as much as the matmuls. Here one kernel takes a
block of ``block_rows`` rows of one member through every layer with the activations kept in
registers: batched exploration planning runs faster, a single plan no faster (a pass at planning
size streams one member's weights either way; docs/journal/speed.md, "The fused forward kernel").

Layers go in pairs (i, i + 1): layer i's output is computed ``chunk`` columns at a time in a loop
and each chunk, activated, is multiplied straight into layer i + 1's accumulator (rows ``chunk``
of its weight). No weight matrix is held whole, and because the chunks are a real loop
(``lax.fori_loop``, not unrolled Python) Triton's software pipeliner prefetches the next chunk's
weights while the current one multiplies (``num_stages``). An odd last layer runs whole.

Arithmetic: bf16 operands, float32 accumulation, bias and SiLU in float32 and rounded to bf16
once per hidden layer: the XLA path's at ``matmul_precision='bf16'`` up to the order of the
float32 sums and where the bias is rounded. Inference only (no gradient); off the GPU the kernel
runs in Pallas's interpreter (``interpret=True``; slow, for tests). XLA does not partition the
kernel: with the rows sharded over several devices it would run all of them on each, so
sharded planning maps the planner over the devices instead (``mpc.MPVICPlanner.plan_batch``'s
``devices``, ``jax.shard_map``), each device's kernel taking its own robots' rows.

``rollout``: trajectory sampling (TS-inf, ``mpc``) for the whole horizon in one kernel. Each
block of one member's particles keeps its states in registers and loops over the H steps:
normalise [s, K, f, s_r], the MLP as above (the last layer as a mean head and a log-variance
head), the log-variance bounds, s' = s + μ + σ ε with ε drawn beforehand. A simulation-preset
plan is then 10 kernel launches for the model instead of 50 passes and the small kernels between
them (docs/journal/speed.md, "The fused rollout kernel").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from mpvic_jax import platform as platform_lib
from mpvic_jax.model.layers import softplus

MIN_WIDTH, MAX_WIDTH = 16, 256  # Triton's dot: every block dimension a power of two >= 16


def _next_power_of_two(n: int) -> int:
  return 1 << (n - 1).bit_length()


def padded_width(width: int) -> int:
  """The kernel's width for a layer of ``width`` features: the next power of two >= 16."""
  return max(MIN_WIDTH, _next_power_of_two(width))


def check_hidden_sizes(hidden_sizes: tuple[int, ...], input_dim: int = 15,
                       output_width: int = 12) -> None:
  """Raises ValueError unless every hidden width is a power of two in [16, 256] (hidden widths
  are not padded, so no FLOP is spent on padding) and the input and output widths, padded to
  powers of two, are at most 256."""
  for width in hidden_sizes:
    if width != padded_width(width) or width > MAX_WIDTH:
      raise ValueError(f"hidden_sizes={hidden_sizes}: the fused kernel needs every width a power "
                       f"of two in [{MIN_WIDTH}, {MAX_WIDTH}]")
  for name, width in (("input_dim", input_dim), ("output width (2 x output_dim)", output_width)):
    if padded_width(width) > MAX_WIDTH:
      raise ValueError(f"{name}={width}: the fused kernel takes at most {MAX_WIDTH}")


def _silu(y):
  return y / (1.0 + jnp.exp(-y))


def _mlp(h, layers, chunk):
  """h (rows, in_p) bf16 through ``layers`` (each a list of (weight ref, bias ref) heads; hidden
  layers have one, the last may have several): the last layer's head outputs, float32."""
  i = 0
  while i < len(layers):
    if i + 1 < len(layers):
      ((w_a, b_a),), heads = layers[i], layers[i + 1]
      step = min(chunk, w_a.shape[1])

      def body(c, accs, h=h, w_a=w_a, b_a=b_a, heads=heads, step=step):
        cols = pl.ds(pl.multiple_of(c * step, step), step)
        a = jnp.dot(h, w_a[:, cols], preferred_element_type=jnp.float32) + b_a[:, cols]
        a = _silu(a).astype(jnp.bfloat16)
        return tuple(acc + jnp.dot(a, w[cols, :], preferred_element_type=jnp.float32)
                     for acc, (w, _) in zip(accs, heads))

      accs = tuple(jnp.zeros((h.shape[0], w.shape[1]), jnp.float32) for w, _ in heads)
      accs = jax.lax.fori_loop(0, w_a.shape[1] // step, body, accs)
      ys = [acc + b[...] for acc, (_, b) in zip(accs, heads)]
      i += 2
    else:
      ys = [jnp.dot(h, w[...], preferred_element_type=jnp.float32) + b[...] for w, b in layers[i]]
      i += 1
    if i < len(layers):
      h = _silu(ys[0]).astype(jnp.bfloat16)
  return ys


def _kernel(num_layers, chunk, x_ref, *refs):
  """One block of rows of one member: x (block_rows, in_p) bf16 -> out (block_rows, out_p) f32."""
  layers = [[(refs[2 * i], refs[2 * i + 1])] for i in range(num_layers)]
  refs[-1][...] = _mlp(x_ref[...], layers, chunk)[0]


def layers_of(params) -> list[tuple[jax.Array, jax.Array]]:
  """[(kernel (B, in, out), bias (B, out))] of an ``EnsembleMLP``'s params, input layer first."""
  p = params["params"]
  names = sorted((k for k in p if k.startswith("EnsembleDense_")), key=lambda k: int(k[14:]))
  return [(p[k]["kernel"], p[k]["bias"]) for k in names]


def prepare(params) -> list[tuple[jax.Array, jax.Array]]:
  """The kernel's operands: each layer's weight in bf16 (B, in_p, out_p) and bias in float32
  (B, 1, out_p), the input rows and output columns zero-padded to powers of two."""
  layers = layers_of(params)
  out = []
  for i, (kernel, bias) in enumerate(layers):
    rows = padded_width(kernel.shape[1]) - kernel.shape[1] if i == 0 else 0
    cols = padded_width(kernel.shape[2]) - kernel.shape[2] if i == len(layers) - 1 else 0
    out.append((jnp.pad(kernel.astype(jnp.bfloat16), ((0, 0), (0, rows), (0, cols))),
                jnp.pad(bias.astype(jnp.float32), ((0, 0), (0, cols)))[:, None, :]))
  return out


def _member_weights(layers):
  """(operands, block specs) of prepared layers [(weight (B, in, out), bias (B, 1, out))]: each
  grid cell (member m, row block r) sees member m's whole weights."""
  operands, specs = [], []
  for kernel, bias in layers:
    operands += [kernel, bias]
    specs += [pl.BlockSpec((None, *kernel.shape[1:]), lambda m, r: (m, 0, 0)),
              pl.BlockSpec((None, 1, kernel.shape[2]), lambda m, r: (m, 0, 0))]
  return operands, specs


# Tuned on an H200 with benchmarks/mlp_forward.py's --sweep grid (docs/journal/speed.md): 32-row
# blocks
# for planning-sized calls, 64-row blocks from LARGE_ROWS rows.
SMALL_BLOCK_ROWS, LARGE_BLOCK_ROWS, LARGE_ROWS = 32, 64, 16384
CHUNK, NUM_WARPS, NUM_STAGES = 64, 4, 3


def default_block_rows(rows: int) -> int:
  """Rows per kernel instance for a call of ``rows`` rows a member (both kernels)."""
  return LARGE_BLOCK_ROWS if rows >= LARGE_ROWS else SMALL_BLOCK_ROWS


def _check_params_unmapped(params_batched, name: str) -> None:
  if any(jax.tree.leaves(params_batched)):
    raise NotImplementedError(f"fused_mlp.{name} maps over its row inputs only: vmap it with the "
                              "parameters (and normaliser) unmapped (in_axes=None)")


def _fold_rows(a: jax.Array, row_axis: int) -> jax.Array:
  """A mapped (N, ...) array whose rows sit at ``row_axis`` of the unmapped shape -> that shape
  with the N axis merged into the rows (robot-major: robot i's rows stay together)."""
  a = jnp.moveaxis(a, 0, row_axis)
  return a.reshape(*a.shape[:row_axis], -1, *a.shape[row_axis + 2:])


def _unfold_rows(a: jax.Array, axis_size: int, row_axis: int) -> jax.Array:
  """The inverse of ``_fold_rows``: the N axis split off the rows at ``row_axis``, back in front."""
  a = a.reshape(*a.shape[:row_axis], axis_size, -1, *a.shape[row_axis + 1:])
  return jnp.moveaxis(a, row_axis, 0)


def available() -> bool:
  """Whether the kernel compiles here (a GPU backend), so that ``ensemble`` uses it; elsewhere
  ``forward`` runs in Pallas's interpreter (tests)."""
  return platform_lib.kernels_compile()


@jax.custom_batching.custom_vmap
def forward(params, x: jax.Array) -> jax.Array:
  """``apply`` with the tuned settings, compiled on GPUs and interpreted elsewhere, and with a
  batching rule: under ``jax.vmap`` the mapped axis is folded into the rows, so N robots' plans
  run as one kernel over N x n rows (Pallas's own rule would pad each robot's rows to a block).

  Args:
    params: ``EnsembleMLP`` parameters (the same for every mapped element).
    x: (B, n, in) or (1, n, in) normalised inputs, as ``apply``.
  Returns:
    (B, n, out) float32.
  """
  return apply(params, x, block_rows=default_block_rows(x.shape[1]), chunk=CHUNK,
               num_warps=NUM_WARPS, num_stages=NUM_STAGES,
               interpret=not platform_lib.kernels_compile())  # not available(): tests patch that


@forward.def_vmap
def _forward_vmap(axis_size, in_batched, params, x):
  params_batched, x_batched = in_batched
  _check_params_unmapped(params_batched, "forward")
  if not x_batched:
    x = jnp.broadcast_to(x, (axis_size, *x.shape))
  return _unfold_rows(forward(params, _fold_rows(x, 1)), axis_size, 1), True


@functools.partial(jax.jit, static_argnames=("block_rows", "chunk", "num_warps", "num_stages",
                                             "interpret"))
def apply(params, x: jax.Array, block_rows: int = SMALL_BLOCK_ROWS, chunk: int = CHUNK,
          num_warps: int = NUM_WARPS, num_stages: int = NUM_STAGES,
          interpret: bool = False) -> jax.Array:
  """The raw last-layer output of ``EnsembleMLP`` (before the log-variance bounds).

  Args:
    params: ``EnsembleMLP`` parameters (hidden widths as ``check_hidden_sizes`` allows).
    x: (B, n, in) normalised inputs, member b's rows in x[b]; or (1, n, in), seen by every
      member (read once per block instead of copied B times).
    block_rows: rows per kernel instance (static; a power of two >= 16).
    chunk: columns of a layer computed per loop iteration (static; a power of two >= 16).
    num_warps, num_stages: Triton's (static).
    interpret: run in Pallas's interpreter (any backend).
  Returns:
    (B, n, out) float32: the last layer's output, as ``EnsembleDense`` returns it.
  """
  layers = prepare(params)
  b = layers[0][0].shape[0]
  shared, (_, n, d_in) = x.shape[0] == 1, x.shape
  if x.shape[0] not in (1, b):
    raise ValueError(f"x has shape {x.shape}; its leading axis must be 1 or num_members={b}")
  d_out = layers_of(params)[-1][0].shape[-1]
  in_p, out_p = layers[0][0].shape[1], layers[-1][0].shape[2]
  n_p = pl.cdiv(n, block_rows) * block_rows
  x = jnp.pad(x.astype(jnp.bfloat16), ((0, 0), (0, n_p - n), (0, in_p - d_in)))
  operands, specs = _member_weights(layers)
  out = pl.pallas_call(
      functools.partial(_kernel, len(layers), chunk),
      out_shape=jax.ShapeDtypeStruct((b, n_p, out_p), jnp.float32),
      grid=(b, n_p // block_rows),
      in_specs=[pl.BlockSpec((None, block_rows, in_p),
                             (lambda m, r: (0, r, 0)) if shared else (lambda m, r: (m, r, 0))),
                *specs],
      out_specs=pl.BlockSpec((None, block_rows, out_p), lambda m, r: (m, r, 0)),
      compiler_params=pl_triton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
      interpret=interpret,
      name="ensemble_mlp_fused",
  )(x, *operands)
  return out[:, :n, :d_out]


# ---------------------------------------------------------------- trajectory-sampling rollout
STATE_DIM = 6  # model inputs are [s (6), K (3), f (3), s_r (3)]; outputs Δs (6) and its logvar


def _rollout_kernel(num_hidden, chunk, horizon, obs_ref, inputs_ref, noise_ref, in_mean_ref,
                    in_std_ref, out_mean_ref, out_std_ref, max_logvar_ref, min_logvar_ref, *refs):
  """One block of rows (particles) of one member through ``horizon`` model steps.

  Rows are laid out as the model input, padded to W columns: state in columns 0-5, the step's
  stiffness, force and target in 6-14 (``inputs_ref``; 0-5 there are zero). obs (rows, W),
  inputs / noise / out (H_p, rows, W) float32; the last layer comes as two heads (mean and raw
  log-variance of Δs, each in columns 0-5 of W)."""
  out_ref = refs[-1]
  pairs = [(refs[2 * i], refs[2 * i + 1]) for i in range(num_hidden + 2)]
  layers = [[pair] for pair in pairs[:num_hidden]] + [pairs[num_hidden:]]
  is_state = jnp.arange(obs_ref.shape[-1])[None, :] < STATE_DIM
  in_mean, in_std = in_mean_ref[...], in_std_ref[...]
  out_mean, out_std = out_mean_ref[...], out_std_ref[...]
  max_logvar, min_logvar = max_logvar_ref[...], min_logvar_ref[...]

  def step(t, state):
    x = jnp.where(is_state, state, inputs_ref[t])
    mean, raw_logvar = _mlp(((x - in_mean) / in_std).astype(jnp.bfloat16), layers, chunk)
    logvar = max_logvar - softplus(max_logvar - raw_logvar)  # layers.bounded_output
    logvar = min_logvar + softplus(logvar - min_logvar)
    delta = mean * out_std + out_mean + jnp.exp(0.5 * logvar) * out_std * noise_ref[t]
    state = jnp.where(is_state, state + delta, 0.0)
    out_ref[t] = state
    return state

  jax.lax.fori_loop(0, horizon, step, obs_ref[...])


@functools.lru_cache(maxsize=None)
def _rollout_rows(horizon: int, settings: tuple):
  """``_rollout_call`` for one horizon and (block_rows, num_warps, num_stages), with a batching
  rule that folds a mapped axis into the rows (as ``forward``'s)."""

  @jax.custom_batching.custom_vmap
  def rollout_rows(params, normaliser, obs, inputs, noise):
    block_rows, num_warps, num_stages = settings
    if block_rows is None:
      block_rows = default_block_rows(obs.shape[1])
    return _rollout_call(params, normaliser, obs, inputs, noise, horizon=horizon,
                         block_rows=block_rows, num_warps=num_warps, num_stages=num_stages,
                         interpret=not platform_lib.kernels_compile())

  @rollout_rows.def_vmap
  def _vmap(axis_size, in_batched, params, normaliser, obs, inputs, noise):
    _check_params_unmapped(in_batched[:2], "rollout")
    obs, inputs, noise = (a if batched else jnp.broadcast_to(a, (axis_size, *a.shape))
                          for a, batched in zip((obs, inputs, noise), in_batched[2:]))
    out = rollout_rows(params, normaliser, _fold_rows(obs, 1), _fold_rows(inputs, 2),
                       _fold_rows(noise, 2))
    return _unfold_rows(out, axis_size, 2), True

  return rollout_rows


def _rollout_operands(params, normaliser):
  """Kernel operands: the hidden layers as ``prepare``'s; the last layer split into a mean head
  and a log-variance head of W columns; normaliser statistics (1, W) and the members' logvar
  bounds (B, 1, W), zero-padded (std padded with ones)."""
  layers = prepare(params)[:-1]
  kernel, bias = layers_of(params)[-1]
  p = params["params"]
  width = layers[0][0].shape[1]  # the padded input width
  out_dim = kernel.shape[-1] // 2
  pad = lambda a, value=0.0: jnp.pad(a.astype(jnp.float32), [(0, 0)] * (a.ndim - 1) +
                                     [(0, width - a.shape[-1])], constant_values=value)
  for head in (slice(0, out_dim), slice(out_dim, 2 * out_dim)):
    layers.append((pad(kernel[..., head]).astype(jnp.bfloat16), pad(bias[..., head])[:, None, :]))
  nz = normaliser
  vectors = [pad(nz.input_mean[None]), pad(nz.input_std[None], 1.0), pad(nz.target_mean[None]),
             pad(nz.target_std[None], 1.0)]
  bounds = [pad(p["max_logvar"])[:, None, :], pad(p["min_logvar"])[:, None, :]]
  return layers, vectors, bounds


@functools.partial(jax.jit, static_argnames=("horizon", "block_rows", "chunk", "num_warps",
                                             "num_stages", "interpret"))
def _rollout_call(params, normaliser, obs, inputs, noise, horizon: int,
                  block_rows: int = SMALL_BLOCK_ROWS, chunk: int = CHUNK,
                  num_warps: int = NUM_WARPS, num_stages: int = NUM_STAGES,
                  interpret: bool = False) -> jax.Array:
  """obs (B, n, W), inputs / noise (B, H_p, n, W) in the kernel's layout -> (B, H_p, n, W)."""
  layers, vectors, bounds = _rollout_operands(params, normaliser)
  b, n, width = obs.shape
  steps = inputs.shape[1]
  n_p = pl.cdiv(n, block_rows) * block_rows
  pad_rows = lambda a, axis: jnp.pad(a, [(0, n_p - n) if i == axis else (0, 0)
                                         for i in range(a.ndim)])
  obs, inputs, noise = pad_rows(obs, 1), pad_rows(inputs, 2), pad_rows(noise, 2)
  rows_spec = pl.BlockSpec((None, block_rows, width), lambda m, r: (m, r, 0))
  steps_spec = pl.BlockSpec((None, steps, block_rows, width), lambda m, r: (m, 0, r, 0))
  vector_spec = pl.BlockSpec((1, width), lambda m, r: (0, 0))
  member_spec = pl.BlockSpec((None, 1, width), lambda m, r: (m, 0, 0))
  operands, specs = _member_weights(layers)
  out = pl.pallas_call(
      functools.partial(_rollout_kernel, len(layers) - 2, chunk, horizon),
      out_shape=jax.ShapeDtypeStruct((b, steps, n_p, width), jnp.float32),
      grid=(b, n_p // block_rows),
      in_specs=[rows_spec, steps_spec, steps_spec, *[vector_spec] * 4, *[member_spec] * 2,
                *specs],
      out_specs=steps_spec,
      compiler_params=pl_triton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
      interpret=interpret,
      name="ensemble_rollout_fused",
  )(obs, inputs, noise, *vectors, *bounds, *operands)
  return out[:, :, :n]


def rollout(params, normaliser, obs: jax.Array, stiffness: jax.Array, force: jax.Array,
            target: jax.Array, noise: jax.Array, block_rows: int | None = None,
            num_warps: int = NUM_WARPS, num_stages: int = NUM_STAGES) -> jax.Array:
  """Trajectory sampling (TS-inf) through the ensemble as one kernel: member b carries its own
  particles for H steps, s' = s + μ_b(x) + σ_b(x) ε, without leaving the kernel between steps
  (one launch for the whole horizon instead of one pass and a few small kernels a step).

  Args:
    params: ``EnsembleMLP`` parameters (widths as ``check_hidden_sizes`` allows).
    normaliser: ``dataset.Normaliser`` (input_mean, input_std (15,); target_mean, target_std
      (6,)).
    obs: (B, n, 6) starting state of member b's n particles (m, m/s).
    stiffness, force, target: (H, B, n, 3) per step (N/m, N, m; broadcastable to that shape).
    noise: (H, B, n, 6) standard normal draws ε.
    block_rows, num_warps, num_stages: kernel settings (static; block_rows None:
      ``default_block_rows`` of the rows a member).
  Returns:
    (H, B, n, 6) the state after each step; vmap folds mapped axes into the rows.
  """
  steps, b, n, _ = noise.shape
  d_in = layers_of(params)[0][0].shape[1]
  if d_in != STATE_DIM + 9:
    raise ValueError(f"fused_mlp.rollout needs the model input [s (6), K, f, s_r (3 each)]; the "
                     f"model takes {d_in} features")
  width = padded_width(d_in)
  shape = (steps, b, n, 3)
  inputs = jnp.concatenate([jnp.zeros((steps, b, n, STATE_DIM), jnp.float32)] + [
      jnp.broadcast_to(jnp.asarray(a, jnp.float32), shape) for a in (stiffness, force, target)],
      axis=-1)
  steps_p = _next_power_of_two(steps)
  to_kernel = lambda a: jnp.pad(jnp.transpose(a, (1, 0, 2, 3)),
                                ((0, 0), (0, steps_p - steps), (0, 0),
                                 (0, width - a.shape[-1])))
  obs = jnp.pad(jnp.asarray(obs, jnp.float32), ((0, 0), (0, 0), (0, width - STATE_DIM)))
  settings = (block_rows, num_warps, num_stages)
  out = _rollout_rows(steps, settings)(params, normaliser, obs, to_kernel(inputs),
                                       to_kernel(jnp.asarray(noise, jnp.float32)))
  return jnp.transpose(out[:, :steps, :, :STATE_DIM], (1, 0, 2, 3))
