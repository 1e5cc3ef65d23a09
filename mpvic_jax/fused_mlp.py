"""The ensemble MLP's forward pass as one fused GPU kernel (Pallas on Triton), for planning.

XLA runs each layer of ``ensemble.EnsembleMLP`` as a cuBLAS/Triton matmul followed by a separate
bias + SiLU kernel that writes the activations to GPU memory and reads them back for the next
layer. A CEM plan is a chain of small forward passes (simulation preset: 10 iterations x 5
horizon steps), so those elementwise kernels and their round trips make up a third of a bf16
plan on an H100 (``benchmarks/cem_latency.py --profile``). Here one kernel instance takes a block
of ``block_rows`` rows of one member through every layer with the activations kept on chip:
bf16 operands, float32 accumulation, bias and SiLU in float32, exactly the arithmetic of the XLA
path at ``matmul_precision='bf16'`` up to the order of the float32 sums.

Inference only (no gradient): training keeps the XLA path. Off the GPU the kernel runs in
Pallas's interpreter (``interpret=True``; slow, for tests); ``ensemble.ProbabilisticEnsemble``
uses it only on GPUs (``EnsembleConfig.fused_inference``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

# Triton's dot needs every block dimension a power of two >= 16; a whole weight matrix of one
# member sits in shared memory (width 256 in bf16: 128 KiB of the H100's 227 KiB).
MIN_WIDTH, MAX_WIDTH = 16, 256
DEFAULT_BLOCK_ROWS, DEFAULT_CHUNK, DEFAULT_WARPS = 64, 64, 4


def padded_width(width: int) -> int:
  """The kernel's width for a layer of ``width`` features: the next power of two >= 16."""
  return max(MIN_WIDTH, 1 << (width - 1).bit_length())


def check_hidden_sizes(hidden_sizes: tuple[int, ...]) -> None:
  """Raises ValueError unless every hidden width is a power of two in [16, 256] (input and
  output widths are padded; hidden widths are not, so that no FLOP is wasted on padding)."""
  for width in hidden_sizes:
    if width != padded_width(width) or width > MAX_WIDTH:
      raise ValueError(f"hidden_sizes={hidden_sizes}: the fused kernel needs every width a power "
                       f"of two in [{MIN_WIDTH}, {MAX_WIDTH}] (fused_inference=True)")


def _silu(y):
  return y / (1.0 + jnp.exp(-y))  # as nn.silu


def _kernel(num_layers, chunk, x_ref, *refs):
  """One block of rows of one member: x (block_rows, in_p) -> out (block_rows, out_p).

  Layers go in pairs (i, i + 1) with layer i's output computed ``chunk`` columns at a time and
  each chunk's activations fed straight into layer i + 1 (rows ``chunk`` of its weight): no
  weight matrix is loaded whole, which would spill registers; an odd last layer runs whole."""
  out_ref = refs[-1]
  weight = lambda layer: refs[2 * layer]
  bias = lambda layer: refs[2 * layer + 1]
  h = x_ref[...]
  layer = 0
  while layer < num_layers:
    if layer + 1 == num_layers:
      y = jnp.dot(h, weight(layer)[...], preferred_element_type=jnp.float32) + bias(layer)[...]
      layer += 1
    else:
      width = weight(layer).shape[1]
      y = None
      for c in range(0, width, min(chunk, width)):
        cols = slice(c, c + min(chunk, width))
        a = jnp.dot(h, weight(layer)[:, cols], preferred_element_type=jnp.float32)
        a = _silu(a + bias(layer)[:, cols]).astype(jnp.bfloat16)
        part = jnp.dot(a, weight(layer + 1)[cols, :], preferred_element_type=jnp.float32)
        y = part if y is None else y + part
      y = y + bias(layer + 1)[...]
      layer += 2
    if layer < num_layers:
      h = _silu(y).astype(jnp.bfloat16)
  out_ref[...] = y


def layers_of(params) -> list[tuple[jax.Array, jax.Array]]:
  """[(kernel (B, in, out), bias (B, out))] of an ``EnsembleMLP``'s params, input layer first."""
  p = params["params"]
  names = sorted((k for k in p if k.startswith("EnsembleDense_")), key=lambda k: int(k[14:]))
  return [(p[k]["kernel"], p[k]["bias"]) for k in names]


@functools.partial(jax.jit, static_argnames=("block_rows", "chunk", "num_warps", "interpret"))
def apply(params, x: jax.Array, block_rows: int = DEFAULT_BLOCK_ROWS, chunk: int = DEFAULT_CHUNK,
          num_warps: int = DEFAULT_WARPS, interpret: bool = False) -> jax.Array:
  """The raw last-layer output of ``EnsembleMLP`` (before the log-variance bounds).

  Args:
    params: ``EnsembleMLP`` parameters (hidden widths checked by ``check_hidden_sizes``).
    x: (B, n, in) normalised inputs, member b's rows in x[b]; or (1, n, in), seen by every
      member (read once per block instead of copied B times).
    block_rows: rows per kernel instance (static; a power of two >= 16).
    chunk: columns of a layer's output computed at a time (static; a power of two >= 16).
    num_warps: Triton warps per instance (static).
    interpret: run in Pallas's interpreter (any backend).
  Returns:
    (B, n, out) float32: the last layer's output, as ``EnsembleDense`` returns it.
  """
  layers = layers_of(params)
  b = layers[0][0].shape[0]
  shared, (_, n, d_in) = x.shape[0] == 1, x.shape
  if x.shape[0] not in (1, b):
    raise ValueError(f"x has shape {x.shape}; its leading axis must be 1 or num_members={b}")
  d_out = layers[-1][0].shape[-1]
  in_p, out_p = padded_width(d_in), padded_width(d_out)
  n_p = pl.cdiv(n, block_rows) * block_rows
  x = jnp.pad(x.astype(jnp.bfloat16), ((0, 0), (0, n_p - n), (0, in_p - d_in)))
  operands, specs = [], []
  for i, (kernel, bias) in enumerate(layers):
    rows = in_p - kernel.shape[1] if i == 0 else 0
    cols = out_p - kernel.shape[2] if i == len(layers) - 1 else 0
    kernel = jnp.pad(kernel.astype(jnp.bfloat16), ((0, 0), (0, rows), (0, cols)))
    bias = jnp.pad(bias.astype(jnp.float32), ((0, 0), (0, cols)))[:, None, :]
    operands += [kernel, bias]
    specs += [pl.BlockSpec((None, *kernel.shape[1:]), lambda m, r: (m, 0, 0)),
              pl.BlockSpec((None, 1, kernel.shape[2]), lambda m, r: (m, 0, 0))]
  out = pl.pallas_call(
      functools.partial(_kernel, len(layers), chunk),
      out_shape=jax.ShapeDtypeStruct((b, n_p, out_p), jnp.float32),
      grid=(b, n_p // block_rows),
      in_specs=[pl.BlockSpec((None, block_rows, in_p),
                             (lambda m, r: (0, r, 0)) if shared else (lambda m, r: (m, r, 0))),
                *specs],
      out_specs=pl.BlockSpec((None, block_rows, out_p), lambda m, r: (m, r, 0)),
      compiler_params=pl_triton.CompilerParams(num_warps=num_warps, num_stages=1),
      interpret=interpret,
      name="ensemble_mlp_fused",
  )(x, *operands)
  return out[:, :n, :d_out]
