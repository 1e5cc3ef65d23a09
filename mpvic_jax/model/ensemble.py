"""Probabilistic ensemble (PE) model of the Cartesian impedance dynamics.

The model maps one transition's inputs ``x = [s (6), K (3), f (3), s_r (3)]`` (``input_dim`` = 15:
TCP position m and velocity m/s relative to home, stiffness N/m, sensed force N, target m) to a
Gaussian over the state change ``Δs = s' - s`` (``output_dim`` = 6). It is an ensemble of B
probabilistic MLPs (PETS, Chua et al. 2018) held as stacked ``[B, in, out]`` weights and evaluated
in one batched matmul per layer (``layers``). Each member outputs a mean and a log-variance, the
latter soft-bounded between learnable per-member limits (init max 0.5, min -10).

Inputs and targets are normalised with statistics of the training data (``dataset.Normaliser``,
fixed during training, refitted by ``fit``); ``predict`` returns means and variances in physical
units. Training (``train_epoch``, ``fit``: ``training.Trainer``) runs an optax transformation,
by default Adam.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from mpvic_jax import platform as platform_lib
from mpvic_jax import sharding
from mpvic_jax._checks import require_float, require_positive_int
from mpvic_jax.model import fused_mlp
from mpvic_jax.model.dataset import (
  INPUT_DIM,
  PREV_STIFFNESS_INPUT_DIM,
  Dataset,
  Normaliser,
  leading_rows_mean,
)
from mpvic_jax.model.layers import EnsembleMLP, bounded_output, check_precision
from mpvic_jax.model.training import Trainer

LOG_2PI = math.log(2.0 * math.pi)
@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
  """Static configuration of the PE model and its training (validated on construction).

  Attributes:
    num_members: B, ensemble members (>= 2 for an epistemic variance).
    hidden_sizes: widths of the hidden layers (SiLU after each).
    input_dim, output_dim: widths of x and Δs; input_dim 18 adds K_prev, the stiffness
      commanded in the step before, to x (``dataset.model_inputs``).
    batch_size: minibatch per member and step: small enough for hundreds of Adam steps per
      epoch at the paper's scale (enough updates for early stopping to act on), large enough
      for each layer's B x batch_size matmul to keep a GPU busy (docs/journal/speed.md).
    learning_rate: Adam step size.
    weight_decay: L2 coefficient on the weight matrices (not biases or log-variance limits).
    logvar_bound_weight: weight of Σ(max_logvar - min_logvar) in the loss.
    holdout_fraction: share of the data ``fit`` holds out for early stopping, in (0, 0.5].
    max_epochs: most epochs ``fit`` runs.
    patience: epochs without improvement before ``fit`` stops.
    improvement_threshold: relative holdout-MSE decrease that counts as improvement.
    matmul_precision: ``layers.PRECISIONS``: 'highest' (full float32), 'tf32' (XLA's default for
      float32 on GPU), 'bf16' (bfloat16 operands and hidden activations, float32 accumulation;
      means and log-variances in float32) or 'bf16-fused' (the same, and on GPUs ``predict``
      runs the whole MLP as one Pallas kernel per block of rows, ``fused_mlp``; it needs hidden
      widths that are powers of two in [16, 256]; the gradient and every other backend take the
      'bf16' XLA path). Training uses it too; 'highest' is exact on every device.
    platform: whose program structure the layers build (``platform.PLATFORMS``; None: JAX's
      default backend).
  """
  num_members: int = 5
  hidden_sizes: tuple[int, ...] = (256, 256, 256)
  input_dim: int = INPUT_DIM
  output_dim: int = 6
  batch_size: int = 256
  learning_rate: float = 1e-3
  weight_decay: float = 5e-5
  logvar_bound_weight: float = 0.01
  holdout_fraction: float = 0.1
  max_epochs: int = 200
  patience: int = 5
  improvement_threshold: float = 0.01
  matmul_precision: str = "highest"
  platform: str | None = None

  def __post_init__(self):
    for name in ("num_members", "input_dim", "output_dim", "batch_size", "max_epochs", "patience"):
      require_positive_int(name, getattr(self, name))
    if self.input_dim not in (INPUT_DIM, PREV_STIFFNESS_INPUT_DIM):
      raise ValueError(f"input_dim={self.input_dim} must be {INPUT_DIM} ([s, K, f, s_r]) or "
                       f"{PREV_STIFFNESS_INPUT_DIM} (and K_prev, the stiffness of the step before)")
    if self.num_members < 2:
      raise ValueError(f"num_members={self.num_members} must be >= 2 (eq. (6) needs B - 1 > 0)")
    if isinstance(self.hidden_sizes, list):  # as read back from a run's config.json
      object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
    if not isinstance(self.hidden_sizes, tuple) or not self.hidden_sizes:
      raise ValueError(f"hidden_sizes={self.hidden_sizes!r} must be a non-empty tuple of ints >= 1")
    for width in self.hidden_sizes:
      require_positive_int("hidden_sizes[i]", width)
    require_float("learning_rate", self.learning_rate, 0.0, low_open=True)
    require_float("weight_decay", self.weight_decay, 0.0)
    require_float("logvar_bound_weight", self.logvar_bound_weight, 0.0)
    require_float("holdout_fraction", self.holdout_fraction, 0.0, 0.5, low_open=True)
    require_float("improvement_threshold", self.improvement_threshold, 0.0, 1.0)
    check_precision(self.matmul_precision)
    platform_lib.check_platform(self.platform)
    if self.matmul_precision == "bf16-fused":
      fused_mlp.check_hidden_sizes(self.hidden_sizes, self.input_dim, 2 * self.output_dim)

  @property
  def takes_prev_stiffness(self) -> bool:
    """Whether the input ends with K_prev, the stiffness commanded in the step before
    (``dataset.model_inputs``)."""
    return self.input_dim == PREV_STIFFNESS_INPUT_DIM

  def holdout_size(self, n: int) -> int:
    """Rows ``fit`` holds out of n transitions: ceil(holdout_fraction * n), at least 1."""
    return max(1, math.ceil(self.holdout_fraction * n))

  def forward_flops(self) -> int:
    """Multiply-add FLOPs (2 per MAC) of one input through all members."""
    widths = (self.input_dim, *self.hidden_sizes, 2 * self.output_dim)
    return 2 * self.num_members * sum(a * b for a, b in zip(widths[:-1], widths[1:]))

@flax.struct.dataclass
class EnsembleState:
  """Everything training changes.

  Attributes:
    params: flax parameters of ``EnsembleMLP`` (kernels (B, in, out), biases (B, out),
      max_logvar / min_logvar (B, output_dim)).
    normaliser: ``Normaliser`` used by ``predict``.
    opt_state: the optimiser's state (``ProbabilisticEnsemble.optimizer``; optax).
    steps: Adam updates applied (int32).
    skipped_steps: minibatches skipped because loss or gradient was not finite (int32).
    epochs: epochs trained (int32).
  """
  params: Any
  normaliser: Normaliser
  opt_state: Any
  steps: jax.Array
  skipped_steps: jax.Array
  epochs: jax.Array

  @property
  def takes_prev_stiffness(self) -> bool:
    """Whether its model reads K_prev (18 inputs, ``EnsembleConfig.takes_prev_stiffness``): what
    the data for it must hold, told by its normaliser's width."""
    return self.normaliser.input_mean.shape[-1] == PREV_STIFFNESS_INPUT_DIM

  def for_inference(self) -> "EnsembleState":
    """This state without the optimiser's (``opt_state=None``): all that ``predict`` and the
    planners read, in fewer device buffers (5 x 3 x 256 with Adam: 17 instead of 38). Pass it to a
    planner called once per control step: a single plan on a GPU pays host time for every
    argument buffer (docs/journal/speed.md, "Where the host time of a single plan goes"). Training
    (``fit``, ``train_epoch``, ``train_steps``) refuses it."""
    return self.replace(opt_state=None)


class ProbabilisticEnsemble(Trainer):
  """The PE model: ``init``, ``predict``, ``train_epoch``, ``evaluate``, ``fit`` (see module doc).

  The methods are pure functions of their array arguments; jit them (``fit`` does) with the
  ensemble closed over: ``jax.jit(ensemble.predict)``.

  ``batch_devices``: train data-parallel over these JAX devices: every minibatch's rows are split
  over them (``config.batch_size`` must divide evenly) and XLA sums the gradients across them;
  the parameters, optimiser state and data must then be replicated there
  (``sharding.replicate``). The numbers equal one device's up to float rounding. None or one
  device: no split.

  ``optimizer``: the optax transformation training runs (default ``optax.adam(learning_rate)``);
  ``learning_rate`` is then not used.
  """

  def __init__(self, config: EnsembleConfig = EnsembleConfig(),
               batch_devices: list | None = None,
               optimizer: optax.GradientTransformation | None = None):
    self.config = config
    self._minibatch_sharding = None
    if batch_devices is not None and len(batch_devices) > 1:
      if config.batch_size % len(batch_devices):
        raise ValueError(f"batch_size={config.batch_size} must be divisible by the "
                         f"{len(batch_devices)} devices each minibatch is split over")
      self._minibatch_sharding = sharding.axis_sharding(list(batch_devices), axis=1, ndim=3)
    self.network = EnsembleMLP(config.num_members, config.hidden_sizes, config.output_dim,
                               config.matmul_precision, config.platform)
    self.optimizer = optax.adam(config.learning_rate) if optimizer is None else optimizer
    self._jit_prepare_fit = jax.jit(self._prepare_fit)
    self._jit_fit_epoch = jax.jit(self._fit_epoch)

  @property
  def num_members(self) -> int:
    return self.config.num_members

  # ---------------------------------------------------------------- model
  def init(self, key: jax.Array) -> EnsembleState:
    """Fresh parameters (identity normaliser) and optimiser state."""
    c = self.config
    params = self.network.init(key, jnp.zeros((c.num_members, 1, c.input_dim)))
    zero = jnp.zeros((), jnp.int32)
    return EnsembleState(params, Normaliser.identity(c.input_dim, c.output_dim),
                         self.optimizer.init(params), zero, zero, zero)

  def _check_width(self, x: jax.Array) -> None:
    if x.ndim < 1 or x.shape[-1] != self.config.input_dim:
      raise ValueError(f"model input has shape {x.shape}; its last axis must be input_dim="
                       f"{self.config.input_dim} ([s (6), K (3), f (3), s_r (3)"
                       f"{', K_prev (3)' if self.config.takes_prev_stiffness else ''}])")

  @property
  def takes_prev_stiffness(self) -> bool:
    """``EnsembleConfig.takes_prev_stiffness`` (what the planner asks a model)."""
    return self.config.takes_prev_stiffness

  @property
  def fused(self) -> bool:
    """Whether ``predict`` runs ``fused_mlp`` ('bf16-fused' on a GPU)."""
    return self.config.matmul_precision == "bf16-fused" and fused_mlp.available()

  def predict_normalised(self, params, normaliser: Normaliser, x: jax.Array,
                         differentiable: bool = False):
    """x (B, n, in) in physical units -> normalised means and log-variances (B, n, out); with
    ``fused``, x may be (1, n, in), seen by every member. ``differentiable`` (static): take the
    XLA path even where ``fused`` (the kernel has no gradient; the training loss needs one)."""
    xn = (x - normaliser.input_mean) / normaliser.input_std
    if self.fused and not differentiable:
      p = params["params"]
      return bounded_output(*jnp.split(fused_mlp.forward(params, xn), 2, axis=-1),
                            p["max_logvar"], p["min_logvar"])
    return self.network.apply(params, xn)

  def fused_rollout(self, state: EnsembleState, obs, stiffness, force, target, noise):
    """Trajectory sampling through the kernel (``fused`` only): ``fused_mlp.rollout`` with this
    state's parameters and normaliser; shapes as there ((H, B, n, 6) states after each step)."""
    return fused_mlp.rollout(state.params, state.normaliser, obs, stiffness, force, target,
                             noise)

  def predict(self, state: EnsembleState, x: jax.Array,
              per_member: bool = False) -> tuple[jax.Array, jax.Array]:
    """Per-member Gaussian over Δs, physical units.

    Args:
      state: ``EnsembleState`` (only params and normaliser are read).
      x: (..., input_dim), which every member sees; or, with ``per_member=True``,
        (B, n, input_dim) where member b sees x[b] (trajectory sampling).
      per_member: static; see ``x``.
    Returns:
      mean, var: (B, ..., output_dim) (B, n, output_dim with ``per_member``).
    """
    x = jnp.asarray(x, jnp.float32)
    self._check_width(x)
    b = self.config.num_members
    if per_member:
      if x.ndim != 3 or x.shape[0] != b:
        raise ValueError(f"per_member input has shape {x.shape}; expected (num_members={b}, n, "
                         f"{self.config.input_dim})")
      xb, batch_shape = x, x.shape[1:2]
    else:
      batch_shape = x.shape[:-1]
      flat = x.reshape(1, -1, x.shape[-1])  # the fused kernel reads one copy for all members
      xb = flat if self.fused else jnp.broadcast_to(flat, (b, *flat.shape[1:]))
    mean_n, logvar_n = self.predict_normalised(state.params, state.normaliser, xb)
    nz = state.normaliser
    mean = mean_n * nz.target_std + nz.target_mean
    var = jnp.exp(logvar_n) * nz.target_std ** 2
    shape = (b, *batch_shape, self.config.output_dim)
    return mean.reshape(shape), var.reshape(shape)

  def evaluate(self, state: EnsembleState, data: Dataset,
               n: jax.Array | int | None = None) -> dict:
    """Per-member scores on the first ``n`` rows of ``data`` (default: all; may be traced):
    ``mse`` (normalised units), ``nll`` (full Gaussian NLL per output, normalised units) and
    ``mse_physical`` (B, output_dim) in physical units²."""
    b = self.config.num_members
    x = jnp.broadcast_to(data.inputs, (b, *data.inputs.shape))
    mean_n, logvar_n = self.predict_normalised(state.params, state.normaliser, x)
    nz = state.normaliser
    yn = (data.targets - nz.target_mean) / nz.target_std
    sq = (mean_n - yn) ** 2  # (B, rows, out)
    row_mean = lambda a, axis: leading_rows_mean(a, n, axis, row_axis=1)
    nll = 0.5 * row_mean(sq * jnp.exp(-logvar_n) + logvar_n + LOG_2PI, (1, 2))
    return {"mse": row_mean(sq, (1, 2)), "nll": nll,
            "mse_physical": row_mean(sq, 1) * nz.target_std ** 2}


def epistemic_variance(means: jax.Array) -> jax.Array:
  """Eq. (6): unbiased variance over members (axis 0, B - 1 denominator) of the member means."""
  return jnp.var(means, axis=0, ddof=1)


def total_variance(means: jax.Array, variances: jax.Array) -> jax.Array:
  """Predictive variance of the equal-weight mixture of the members' Gaussians (law of total
  variance): mean aleatoric variance + (biased) spread of the means. Inputs (B, ..., d)."""
  return jnp.mean(variances, axis=0) + jnp.var(means, axis=0)


