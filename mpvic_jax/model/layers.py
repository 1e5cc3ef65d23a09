"""The ensemble's network: B independent MLPs held as stacked ``[B, in, out]`` weights, each
layer one batched matmul, and the PETS log-variance bound.

``EnsembleMLP`` maps normalised inputs (B, n, in) to normalised means and log-variances
(B, n, out). The matmul precision (``PRECISIONS``) and the platform whose program structure to
build (``platform.PLATFORMS``; None: JAX's default backend) are static settings.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mpvic_jax import platform as platform_lib

PRECISIONS = ("highest", "tf32", "bf16", "bf16-fused")

def check_precision(precision: str, name: str = "matmul_precision") -> None:
  """Raises ``ValueError`` naming the setting ``name`` unless ``precision`` is in PRECISIONS."""
  if precision not in PRECISIONS:
    raise ValueError(f"{name}={precision!r} must be one of {PRECISIONS}")



def dot_settings(precision: str):
  """(lax precision, operand dtype or None) of a float32 matmul at ``precision`` (PRECISIONS)."""
  if precision == "highest":
    return jax.lax.Precision.HIGHEST, None
  if precision == "tf32":
    return jax.lax.Precision.DEFAULT, None
  return jax.lax.Precision.DEFAULT, jnp.bfloat16


class EnsembleDense(nn.Module):
  """B independent dense layers: (B, n, in) -> (B, n, features) in one batched matmul.

  ``hidden`` layers at 'bf16' return bfloat16 on accelerators (accumulated in float32, rounded
  once): their output only feeds the next bf16 matmul, and at exploration batch sizes the
  float32 round trip of these activations through GPU memory costs more than the matmuls. On
  the CPU they return float32 (bias and SiLU in float32, rounded to bf16 by the next layer, as
  ``fused_mlp``'s kernel does): XLA's CPU code for bf16 elementwise work is slow, and with it
  a bf16 plan ran slower than float32 (docs/journal/speed.md, "bf16 planning on the CPU"). Every
  other layer and precision returns float32."""
  num_members: int
  features: int
  precision: str = "highest"
  hidden: bool = False
  heads: int = 1
  platform: str | None = None  # the structure of this platform's program (None: JAX's default)

  @nn.compact
  def __call__(self, x):
    """(B, n, in) -> (B, n, features); with ``heads`` > 1 a tuple of ``heads`` equal column
    blocks (B, n, features / heads) of that output (one weight matrix all the same). On the
    CPU each head is its own matmul: elementwise code on a column slice of a narrow output
    (the log-variance half of [5, n, 12]) is not vectorised by XLA's CPU backend, so it is kept
    on a matmul's own output (docs/journal/speed.md, "bf16 planning on the CPU")."""
    init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=-2,
                                            out_axis=-1, batch_axis=(0,))
    kernel = self.param("kernel", init, (self.num_members, x.shape[-1], self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.num_members, self.features))
    precision, operand_dtype = dot_settings(self.precision)
    on_cpu = platform_lib.is_cpu(self.platform)  # XLA's CPU code wants the two choices below
    out_dtype = jnp.float32
    if operand_dtype is not None:
      x, kernel = x.astype(operand_dtype), kernel.astype(operand_dtype)
      if self.hidden and not on_cpu:
        out_dtype, bias = operand_dtype, bias.astype(operand_dtype)
    dense = lambda w, b: jnp.einsum("bni,bio->bno", x, w, precision=precision,
                                    preferred_element_type=out_dtype) + b[:, None, :]
    if self.heads == 1:
      return dense(kernel, bias)
    if not on_cpu:
      return tuple(jnp.split(dense(kernel, bias), self.heads, axis=-1))
    return tuple(dense(w, b) for w, b in zip(jnp.split(kernel, self.heads, axis=-1),
                                             jnp.split(bias, self.heads, axis=-1)))


class EnsembleMLP(nn.Module):
  """Normalised inputs (B, n, in) -> normalised means (B, n, out) and log-variances (B, n, out)."""
  num_members: int
  hidden_sizes: tuple[int, ...]
  output_dim: int
  precision: str = "highest"
  platform: str | None = None

  @nn.compact
  def __call__(self, x):
    for width in self.hidden_sizes:
      x = silu(EnsembleDense(self.num_members, width, self.precision, hidden=True,
                             platform=self.platform)(x))
    mean, raw_logvar = EnsembleDense(self.num_members, 2 * self.output_dim, self.precision,
                                     platform=self.platform,
                                     heads=2)(x)
    shape = (self.num_members, self.output_dim)
    return bounded_output(mean, raw_logvar,
                          self.param("max_logvar", nn.initializers.constant(0.5), shape),
                          self.param("min_logvar", nn.initializers.constant(-10.0), shape))


def silu(x: jax.Array) -> jax.Array:
  """x · sigmoid(x), written 0.5 x (1 + tanh(x / 2)) (the same function): XLA's CPU code for it
  is faster than for flax's ``nn.silu`` (docs/journal/speed.md, "bf16 planning on the CPU")."""
  return 0.5 * x * (1.0 + jnp.tanh(0.5 * x))


def softplus(x: jax.Array) -> jax.Array:
  """log(1 + e^x) as max(x, 0) + log(1 + e^-|x|). Not log1p: XLA's CPU code for log1p (inside
  flax's softplus) is scalar at the optimisation level ``mpvic_jax`` sets (``_xla_flags``), and
  slow in the planner's log-variance bound. The two differ by under 6e-8 absolute (where
  e^-|x| < 6e-8, 1 + e^-|x| rounds to 1). max(x, 0) is written (x + |x|) / 2 (the same
  numbers) so that autodiff's gradient is sigmoid(x) at x = 0 too (0.5, not max's 0)."""
  return 0.5 * (x + jnp.abs(x)) + jnp.log(1.0 + jnp.exp(-jnp.abs(x)))


def bounded_output(mean: jax.Array, raw_logvar: jax.Array, max_logvar: jax.Array,
                   min_logvar: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The last layer's two halves, mean and raw log-variance (B, n, out) -> mean and
  log-variance (B, n, out), the log-variance soft-bounded between the members' learnt limits
  (B, out) (PETS)."""
  max_logvar, min_logvar = max_logvar[:, None, :], min_logvar[:, None, :]
  logvar = max_logvar - softplus(max_logvar - raw_logvar)
  logvar = min_logvar + softplus(logvar - min_logvar)
  return mean, logvar

