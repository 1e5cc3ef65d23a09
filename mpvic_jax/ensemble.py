"""Probabilistic ensemble (PE) model of the Cartesian impedance dynamics, and its training.

The model maps one transition's inputs ``x = [s (6), K (3), f (3), s_r (3)]`` (``input_dim`` = 15:
TCP position m and velocity m/s relative to home, stiffness N/m, sensed force N, target m) to a
Gaussian over the state change ``Δs = s' - s`` (``output_dim`` = 6). It is an ensemble of B
probabilistic MLPs (PETS, Chua et al. 2018) held as stacked ``[B, in, out]`` weights and evaluated
in one batched matmul per layer. Each member outputs a mean and a log-variance, the latter
soft-bounded between learnable per-member limits (init max 0.5, min -10).

Inputs and targets are normalised with statistics of the training data (``Normaliser``, fixed
during training, refitted by ``fit``); ``predict`` returns means and variances in physical units.

Training (``train_epoch``): Gaussian NLL (PETS form, ``(μ - y)² e^{-log σ²} + log σ²`` averaged
over samples and outputs, per member) + ``logvar_bound_weight · Σ(max_logvar - min_logvar)`` +
``weight_decay · Σ‖W‖²``, minimised with optax Adam; each member draws minibatches from its own
bootstrap resample; one epoch (shuffle + all minibatches) is one loop in one jit. A minibatch whose
loss or gradient is not finite is skipped (parameters and optimiser state unchanged) and counted.
``fit`` splits off a holdout set, refits the normaliser, and runs epochs until no member's holdout
MSE improved by ``improvement_threshold`` (relative) for ``patience`` epochs, keeping each member's
best parameters.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpvic_jax import fused_mlp, sharding
from mpvic_jax._checks import require_float, require_positive_int

PRECISIONS = ("highest", "tf32", "bf16", "bf16-fused")

LOG_2PI = math.log(2.0 * math.pi)


def check_precision(precision: str, name: str = "matmul_precision") -> None:
  """Raises ``ValueError`` naming the setting ``name`` unless ``precision`` is in PRECISIONS."""
  if precision not in PRECISIONS:
    raise ValueError(f"{name}={precision!r} must be one of {PRECISIONS}")


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
  """Static configuration of the PE model and its training (validated on construction).

  Attributes:
    num_members: B, ensemble members (>= 2 for an epistemic variance).
    hidden_sizes: widths of the hidden layers (SiLU after each).
    input_dim, output_dim: widths of x and Δs.
    batch_size: minibatch per member and step. 256 keeps 390 Adam steps per epoch at 100 000
      transitions (enough updates per epoch for early stopping to act on) while each layer's
      matmul is B x 256 rows, large enough to keep a GPU busy.
    learning_rate: Adam step size.
    weight_decay: L2 coefficient on the weight matrices (not biases or log-variance limits).
    logvar_bound_weight: weight of Σ(max_logvar - min_logvar) in the loss.
    holdout_fraction: share of the data ``fit`` holds out for early stopping, in (0, 0.5].
    max_epochs: most epochs ``fit`` runs.
    patience: epochs without improvement before ``fit`` stops.
    improvement_threshold: relative holdout-MSE decrease that counts as improvement.
    matmul_precision: 'highest' (full float32), 'tf32' (XLA's default for float32 on GPU) or
      'bf16' (bfloat16 operands and hidden activations, float32 accumulation; means and
      log-variances in float32) or 'bf16-fused' (the same, and ``predict`` runs the whole MLP
      as one Pallas kernel per block of rows on GPUs, ``fused_mlp``: 1.9x faster at
      exploration batch sizes; needs hidden widths that are powers of two in [16, 256]; the
      gradient and every other backend take the 'bf16' XLA path). Training uses it too;
      'highest' is exact on every device.
  """
  num_members: int = 5
  hidden_sizes: tuple[int, ...] = (256, 256, 256)
  input_dim: int = 15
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

  def __post_init__(self):
    for name in ("num_members", "input_dim", "output_dim", "batch_size", "max_epochs", "patience"):
      require_positive_int(name, getattr(self, name))
    if self.num_members < 2:
      raise ValueError(f"num_members={self.num_members} must be >= 2 (eq. (6) needs B - 1 > 0)")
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
    if self.matmul_precision == "bf16-fused":
      fused_mlp.check_hidden_sizes(self.hidden_sizes, self.input_dim, 2 * self.output_dim)

  def forward_flops(self) -> int:
    """Multiply-add FLOPs (2 per MAC) of one input through all members."""
    widths = (self.input_dim, *self.hidden_sizes, 2 * self.output_dim)
    return 2 * self.num_members * sum(a * b for a, b in zip(widths[:-1], widths[1:]))


class Dataset(NamedTuple):
  """Model-learning data. inputs: (n, input_dim); targets: (n, output_dim) state changes Δs."""
  inputs: jax.Array
  targets: jax.Array


def model_inputs(obs, stiffness, force, target, xp=jnp) -> jax.Array:
  """Concatenates (..., 6), (..., 3), (..., 3), (..., 3) into the model input (..., 15).
  ``xp``: the array module (``numpy`` builds it on the host, compiling nothing)."""
  return xp.concatenate([obs, stiffness, force, target], axis=-1)


def dataset_from_transitions(obs, stiffness, force, target, next_obs, xp=jnp) -> Dataset:
  """A ``Dataset`` from transition arrays of shape (n, ...) (e.g. ``env.Transition`` fields);
  ``xp`` as in ``model_inputs``."""
  obs, stiffness, force, target, next_obs = (xp.asarray(a, xp.float32) for a in
                                             (obs, stiffness, force, target, next_obs))
  return Dataset(model_inputs(obs, stiffness, force, target, xp), next_obs - obs)


@flax.struct.dataclass
class Normaliser:
  """Per-feature statistics (training data): inputs (input_dim,), targets (output_dim,)."""
  input_mean: jax.Array
  input_std: jax.Array
  target_mean: jax.Array
  target_std: jax.Array

  @classmethod
  def identity(cls, input_dim: int, output_dim: int) -> "Normaliser":
    return cls(jnp.zeros(input_dim), jnp.ones(input_dim), jnp.zeros(output_dim), jnp.ones(output_dim))

  @classmethod
  def from_data(cls, data: Dataset, n: jax.Array | int | None = None) -> "Normaliser":
    """Mean and std of each feature over the first ``n`` rows (default: all; may be traced);
    a (near-)constant feature gets std 1."""
    def stats(a):
      mean = leading_rows_mean(a, n, axis=0)
      std = jnp.sqrt(leading_rows_mean((a - mean) ** 2, n, axis=0))
      return mean, jnp.where(std < 1e-6, 1.0, std)
    return cls(*stats(data.inputs), *stats(data.targets))


@flax.struct.dataclass
class EnsembleState:
  """Everything training changes.

  Attributes:
    params: flax parameters of ``EnsembleMLP`` (kernels (B, in, out), biases (B, out),
      max_logvar / min_logvar (B, output_dim)).
    normaliser: ``Normaliser`` used by ``predict``.
    opt_state: optax Adam state.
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

  def for_inference(self) -> "EnsembleState":
    """This state without the optimiser's (``opt_state=None``): all that ``predict`` and the
    planners read, in fewer device buffers (5 x 3 x 256 with Adam: 17 instead of 38). Pass it to a
    planner called once per control step: a single plan on a GPU pays host time for every
    argument buffer (docs/speed.md, "Where the host time of a single plan goes"). Training
    (``fit``, ``train_epoch``, ``train_steps``) refuses it."""
    return self.replace(opt_state=None)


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
  a bf16 plan ran slower than float32 (docs/speed.md, "bf16 planning on the CPU"). Every other layer
  and precision returns float32."""
  num_members: int
  features: int
  precision: str = "highest"
  hidden: bool = False
  heads: int = 1

  @nn.compact
  def __call__(self, x):
    """(B, n, in) -> (B, n, features); with ``heads`` > 1 a tuple of ``heads`` equal column
    blocks (B, n, features / heads) of that output (one weight matrix all the same). On the
    CPU each head is its own matmul: elementwise code on a column slice of a narrow output
    (the log-variance half of [5, n, 12]) is not vectorised by XLA's CPU backend and took ~1 ms
    a pass at planning size, against ~0.2 ms on a matmul's own output (docs/speed.md, "bf16
    planning on the CPU")."""
    init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=-2,
                                            out_axis=-1, batch_axis=(0,))
    kernel = self.param("kernel", init, (self.num_members, x.shape[-1], self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.num_members, self.features))
    precision, operand_dtype = dot_settings(self.precision)
    on_cpu = jax.default_backend() == "cpu"  # XLA's CPU code wants the two choices below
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

  @nn.compact
  def __call__(self, x):
    for width in self.hidden_sizes:
      x = silu(EnsembleDense(self.num_members, width, self.precision, hidden=True)(x))
    mean, raw_logvar = EnsembleDense(self.num_members, 2 * self.output_dim, self.precision,
                                     heads=2)(x)
    shape = (self.num_members, self.output_dim)
    return bounded_output(mean, raw_logvar,
                          self.param("max_logvar", nn.initializers.constant(0.5), shape),
                          self.param("min_logvar", nn.initializers.constant(-10.0), shape))


def silu(x: jax.Array) -> jax.Array:
  """x · sigmoid(x), written 0.5 x (1 + tanh(x / 2)) (the same function): XLA's CPU code for it
  made float32 plans 8-11% faster than flax's ``nn.silu`` (docs/speed.md, "bf16 planning on the
  CPU")."""
  return 0.5 * x * (1.0 + jnp.tanh(0.5 * x))


def softplus(x: jax.Array) -> jax.Array:
  """log(1 + e^x) as max(x, 0) + log(1 + e^-|x|). Not log1p: XLA's CPU code for log1p (inside
  flax's softplus) is scalar at the optimisation level ``mpvic_jax`` sets (``_xla_flags``), 5x
  slower in the planner's log-variance bound. The two differ by under 6e-8 absolute (where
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


class ProbabilisticEnsemble:
  """The PE model: ``init``, ``predict``, ``train_epoch``, ``evaluate``, ``fit`` (see module doc).

  The methods are pure functions of their array arguments; jit them (``fit`` does) with the
  ensemble closed over: ``jax.jit(ensemble.predict)``.

  ``batch_devices``: train data-parallel over these JAX devices: every minibatch's rows are split
  over them (``config.batch_size`` must divide evenly) and XLA sums the gradients across them;
  the parameters, optimiser state and data must then be replicated there
  (``sharding.replicate``). The numbers equal one device's up to float rounding. None or one
  device: no split.
  """

  def __init__(self, config: EnsembleConfig = EnsembleConfig(),
               batch_devices: list | None = None):
    self.config = config
    self._minibatch_sharding = None
    if batch_devices is not None and len(batch_devices) > 1:
      if config.batch_size % len(batch_devices):
        raise ValueError(f"batch_size={config.batch_size} must be divisible by the "
                         f"{len(batch_devices)} devices each minibatch is split over")
      self._minibatch_sharding = sharding.axis_sharding(list(batch_devices), axis=1, ndim=3)
    self.network = EnsembleMLP(config.num_members, config.hidden_sizes, config.output_dim,
                               config.matmul_precision)
    self.optimizer = optax.adam(config.learning_rate)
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
                       f"{self.config.input_dim} ([s (6), K (3), f (3), s_r (3)])")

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

  # ---------------------------------------------------------------- training
  def _loss(self, params, normaliser: Normaliser, x, y):
    """x (B, m, in), y (B, m, out) physical. Returns (scalar loss, (per-member nll, mse))."""
    mean_n, logvar_n = self.predict_normalised(params, normaliser, x, differentiable=True)
    yn = (y - normaliser.target_mean) / normaliser.target_std
    sq = (mean_n - yn) ** 2
    nll_member = jnp.mean(sq * jnp.exp(-logvar_n) + logvar_n, axis=(1, 2))  # (B,)
    p = params["params"]
    bound = jnp.sum(p["max_logvar"]) - jnp.sum(p["min_logvar"])
    l2 = sum(jnp.sum(leaf ** 2) for path, leaf in jax.tree_util.tree_leaves_with_path(p)
             if path[-1].key == "kernel")
    loss = jnp.sum(nll_member) + self.config.logvar_bound_weight * bound
    loss = loss + self.config.weight_decay * l2
    return loss, (nll_member, jnp.mean(sq, axis=(1, 2)))

  def epoch_batches(self, bootstrap: jax.Array, key: jax.Array,
                    n: jax.Array | int | None = None) -> jax.Array:
    """(S, B, batch) int32 row indices of one epoch, S = rows // batch_size: every member
    shuffles the first ``n`` (default: all; may be traced) of its bootstrap indices (B, rows);
    the first ``n // batch_size`` minibatches hold only those. Padding entries past ``n`` never
    change the order of the first ``n`` (``_row_order``)."""
    c = self.config
    rows = bootstrap.shape[1]
    n = rows if n is None else n
    order = jax.vmap(lambda k: _row_order(k, rows, n))(jax.random.split(key, c.num_members))
    shuffled = jnp.take_along_axis(bootstrap, order, axis=1)
    steps = rows // c.batch_size
    batches = shuffled[:, :steps * c.batch_size].reshape(c.num_members, steps, c.batch_size)
    return jnp.swapaxes(batches, 0, 1)

  def train_steps(self, state: EnsembleState, data: Dataset, batches: jax.Array,
                  steps: jax.Array) -> tuple[EnsembleState, dict]:
    """Adam steps on the first ``steps`` minibatches of ``batches`` (S, B, batch) of ``data``
    (any rows past those indexed are ignored). ``steps`` may be traced, so one compile serves
    every data size up to ``data``'s: ``fit`` pads to a capacity. Returns (new state, metrics as
    ``train_epoch``)."""
    _require_optimiser_state(state)
    grad_fn = jax.value_and_grad(self._loss, has_aux=True)
    b = self.config.num_members

    def minibatch(i, carry):
      params, opt_state, skipped, sums = carry
      x, y = data.inputs[batches[i]], data.targets[batches[i]]  # (B, batch, in / out)
      if self._minibatch_sharding is not None:  # data-parallel: rows split over the devices
        x, y = (jax.lax.with_sharding_constraint(a, self._minibatch_sharding) for a in (x, y))
      (loss, (nll, mse)), grads = grad_fn(params, state.normaliser, x, y)
      updates, new_opt_state = self.optimizer.update(grads, opt_state, params)
      new_params = optax.apply_updates(params, updates)
      finite = jnp.isfinite(loss) & _all_finite(grads)
      keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
      sums = jax.tree.map(lambda total, value: total + jnp.where(finite, value, 0), sums,
                          (loss, nll, mse, jnp.ones((), jnp.int32)))
      return (keep(new_params, params), keep(new_opt_state, opt_state),
              skipped + (~finite).astype(jnp.int32), sums)

    zeros = (jnp.zeros(()), jnp.zeros(b), jnp.zeros(b), jnp.zeros((), jnp.int32))
    params, opt_state, skipped, (loss, nll, mse, used) = jax.lax.fori_loop(
        0, steps, minibatch, (state.params, state.opt_state, jnp.zeros((), jnp.int32), zeros))
    used = jnp.maximum(used, 1)
    metrics = {"loss": loss / used, "train_nll": nll / used, "train_mse": mse / used,
               "skipped": skipped}
    new_state = state.replace(params=params, opt_state=opt_state,
                              steps=state.steps + steps - skipped,
                              skipped_steps=state.skipped_steps + skipped, epochs=state.epochs + 1)
    return new_state, metrics

  def train_epoch(self, state: EnsembleState, data: Dataset, bootstrap: jax.Array,
                  key: jax.Array, n: jax.Array | int | None = None) -> tuple[EnsembleState, dict]:
    """One epoch: every member shuffles its bootstrap indices and takes all full minibatches
    (``epoch_batches`` then ``train_steps``, one loop in one jit).

    Args:
      state: current ``EnsembleState`` (its normaliser is used, not changed).
      data: training ``Dataset`` with rows >= n rows.
      bootstrap: (B, rows) int32 row indices of each member's resample (``bootstrap_indices``).
      key: PRNG key of this epoch's shuffles.
      n: how many leading bootstrap entries are real (default: all; may be traced).
    Returns:
      (new state, metrics): ``loss`` (mean over minibatches), ``train_nll``/``train_mse`` (B,)
      (normalised units, means over minibatches), ``skipped`` (minibatches skipped this epoch).
    """
    n = bootstrap.shape[1] if n is None else n
    batches = self.epoch_batches(bootstrap, key, n)
    return self.train_steps(state, data, batches, n // self.config.batch_size)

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

  def bootstrap_indices(self, key: jax.Array, n: jax.Array | int,
                        rows: int | None = None) -> jax.Array:
    """(B, rows) int32 (rows defaults to n): each member's resample of n rows with replacement;
    entries past n are padding. Entry i of member b depends only on (key, b, i), so the first n
    are the same for every rows >= n."""
    rows = n if rows is None else rows
    return jax.vmap(lambda k: jax.random.randint(k, (rows,), 0, n, dtype=jnp.int32))(
        jax.random.split(key, self.config.num_members))

  def check_data(self, data: Dataset, name: str = "data") -> None:
    """Raises ValueError (before any compile) for data the model cannot train on."""
    c = self.config
    inputs, targets = np.asarray(data.inputs), np.asarray(data.targets)
    if inputs.ndim != 2 or inputs.shape[1] != c.input_dim:
      raise ValueError(f"{name}.inputs has shape {inputs.shape}; expected (n, {c.input_dim})")
    if targets.ndim != 2 or targets.shape[1] != c.output_dim:
      raise ValueError(f"{name}.targets has shape {targets.shape}; expected (n, {c.output_dim})")
    if len(inputs) != len(targets):
      raise ValueError(f"{name}: {len(inputs)} inputs but {len(targets)} targets")
    if len(inputs) == 0:
      raise ValueError(f"{name} is empty (0 transitions)")
    for field, array in (("inputs", inputs), ("targets", targets)):
      bad = ~np.isfinite(array)
      if bad.any():
        rows = np.unique(np.nonzero(bad)[0])
        raise ValueError(f"{name}.{field} has {len(rows)} row(s) with non-finite values "
                         f"(first: row {rows[0]}); drop them before training")

  def holdout_size(self, n: int) -> int:
    """Rows ``fit`` holds out of n: ceil(holdout_fraction * n), at least 1."""
    return max(1, math.ceil(self.config.holdout_fraction * n))

  def split_holdout(self, data: Dataset, key: jax.Array, n: jax.Array | int | None = None,
                    n_hold: jax.Array | int | None = None) -> tuple[Dataset, Dataset]:
    """Random (train, holdout) split of the first ``n`` rows of ``data`` (default: all) with
    ``n_hold`` (default ``holdout_size(n)``) held out; both may be traced. Without ``n``:
    train has n - n_hold rows, holdout n_hold. With ``n``: train keeps ``data``'s row count
    (its first n - n_hold rows are the split) and holdout has ``holdout_size(rows)`` (its first
    n_hold). Padding rows past n never change the split of the first n."""
    rows = data.inputs.shape[0]
    take = lambda idx: Dataset(data.inputs[idx], data.targets[idx])
    if n is None:
      n_hold = self.holdout_size(rows) if n_hold is None else n_hold
      order = _row_order(key, rows, rows)
      return take(order[n_hold:]), take(order[:n_hold])
    order = _row_order(key, rows, n)
    return take(jnp.roll(order, -n_hold)), take(order[:self.holdout_size(rows)])

  def _prepare_fit(self, data: Dataset, n: jax.Array, n_hold: jax.Array, key_split: jax.Array,
                   key_boot: jax.Array):
    """The first n of ``data``'s rows split, normalised and resampled (``fit``, in one jit)."""
    train, hold = self.split_holdout(data, key_split, n, n_hold)
    normaliser = Normaliser.from_data(train, n - n_hold)
    bootstrap = self.bootstrap_indices(key_boot, n - n_hold, data.inputs.shape[0])
    return train, hold, normaliser, bootstrap

  def _fit_epoch(self, state, best, train, bootstrap, n_train, hold, n_hold, key):
    """One epoch of ``fit`` (one jit): train on the first ``n_train`` rows (0: no step, to
    score the starting parameters with the same program), score the holdout, and keep each
    member's best. ``best`` = (params, holdout mse (B,), holdout nll (B,))."""
    state, metrics = self.train_epoch(state, train, bootstrap, key, n_train)
    scores = self.evaluate(state, hold, n_hold)
    best_params, best_mse, improved = _keep_best(state.params, best[0], scores["mse"], best[1],
                                                 self.config.improvement_threshold)
    best = (best_params, best_mse, jnp.where(improved, scores["nll"], best[2]))
    row = {"loss": metrics["loss"], "train_mse": jnp.mean(metrics["train_mse"]),
           "holdout_mse": jnp.mean(scores["mse"]), "holdout_nll": jnp.mean(scores["nll"]),
           "skipped": metrics["skipped"], "improved": jnp.any(improved)}
    return state, best, row

  def fit(self, state: EnsembleState, data: Dataset, key: jax.Array,
          progress: Callable[[int, dict], None] | None = None,
          max_epochs: int | None = None,
          capacity: int | None = None) -> tuple[EnsembleState, dict]:
    """Trains to early stop on a holdout split of ``data`` (see module doc).

    Args:
      state: starting ``EnsembleState`` (warm start: parameters and Adam moments are kept).
      data: all transitions; ``holdout_fraction`` of them are held out.
      key: PRNG key; same key and data give the same result.
      progress: optional ``progress(epoch, metrics)`` called after every epoch (host floats).
      max_epochs: overrides ``config.max_epochs`` for this call.
      capacity: the most transitions later fits will see (e.g. the buffer's): the data is
        padded to it on the host, so every fit up to it runs the same two compiled programs
        (split + normaliser + bootstrap, and one epoch); the padding is never trained on or
        scored. The split, bootstrap and shuffles do not depend on the padding; only the float
        sums' order does. None: exactly this data's size.
    Returns:
      (state with each member's best parameters, summary dict: epochs, best holdout mse/nll per
      member, skipped minibatches, history of per-epoch means).
    """
    c = self.config
    max_epochs = c.max_epochs if max_epochs is None else max_epochs
    require_positive_int("max_epochs", max_epochs)
    _require_optimiser_state(state)  # before any compile (train_steps again, at trace time)
    self.check_data(data)
    n = len(data.inputs)
    n_hold = self.holdout_size(n)
    n_train = n - n_hold
    if n_train < c.batch_size:
      raise ValueError(f"batch_size={c.batch_size} is larger than the {n_train} training "
                       f"transitions left after holding out {c.holdout_fraction:.0%} of {n}")
    if capacity is not None and capacity < n:
      raise ValueError(f"capacity={capacity} is smaller than the {n} transitions given")
    rows = n if capacity is None else capacity
    padded = Dataset(*(jnp.asarray(np.pad(np.asarray(a, np.float32), ((0, rows - n), (0, 0))))
                       for a in data))
    key_split, key_boot, key_epochs = jax.random.split(key, 3)
    n_train, n_hold = jnp.int32(n_train), jnp.int32(n_hold)
    train, hold, normaliser, bootstrap = self._jit_prepare_fit(padded, jnp.int32(n), n_hold,
                                                               key_split, key_boot)
    state = state.replace(normaliser=normaliser)
    inf = jnp.full(c.num_members, jnp.inf, jnp.float32)  # not weak-typed: one compile
    epoch_keys = jax.random.split(key_epochs, max_epochs)
    _, best, _ = self._jit_fit_epoch(state, (state.params, inf, inf), train, bootstrap,
                                     jnp.int32(0), hold, n_hold, epoch_keys[0])  # the start
    history, since_improved, skipped = [], 0, 0
    for epoch, epoch_key in enumerate(epoch_keys):
      state, best, row = self._jit_fit_epoch(state, best, train, bootstrap, n_train, hold,
                                             n_hold, epoch_key)
      row = jax.device_get(row)  # the one host sync of an epoch
      improved = bool(row.pop("improved"))
      row = {"epoch": epoch + 1, **{k: float(v) for k, v in row.items() if k != "skipped"},
             "skipped": int(row["skipped"])}
      skipped += row["skipped"]
      history.append(row)
      if progress is not None:
        progress(epoch + 1, row)
      since_improved = 0 if improved else since_improved + 1
      if since_improved >= c.patience:
        break
    state = state.replace(params=best[0])
    summary = {"epochs": len(history), "train_size": int(n_train), "holdout_size": int(n_hold),
               "holdout_mse": np.asarray(best[1]).tolist(),
               "holdout_nll": np.asarray(best[2]).tolist(),
               "skipped_minibatches": skipped, "history": history}
    return state, summary


def leading_rows_mean(a: jax.Array, n: jax.Array | int | None, axis, row_axis: int = 0):
  """Mean of ``a`` over ``axis`` counting only the first ``n`` entries along ``row_axis``
  (default: all; ``n`` may be traced): the padding rows past n are ignored."""
  rows = a.shape[row_axis]
  shape = [1] * a.ndim
  shape[row_axis] = rows
  valid = jnp.broadcast_to((jnp.arange(rows) < (rows if n is None else n)).reshape(shape), a.shape)
  return jnp.sum(jnp.where(valid, a, 0.0), axis=axis) / jnp.sum(valid, axis=axis)


def _row_order(key: jax.Array, rows: int, n: jax.Array | int) -> jax.Array:
  """(rows,) int32: a random order of the rows 0..n-1, then the rows n..rows-1 (any order).
  Row i's random draw depends only on (key, i) (threefry is counter-based), and ties fall to the
  lower index, so the first n entries are the same for every rows >= n."""
  index = jnp.arange(rows, dtype=jnp.int32)
  bits = jax.random.bits(key, (rows,), jnp.uint32)
  return jnp.lexsort((index, bits, index >= n)).astype(jnp.int32)


def _keep_best(params, best_params, mse, best_mse, threshold):
  """Per member: take ``params`` where its holdout mse improved by ``threshold`` (relative)."""
  improved = (best_mse - mse) > threshold * jnp.abs(best_mse)
  improved = improved | ~jnp.isfinite(best_mse) & jnp.isfinite(mse)

  def select(new, old):  # every parameter has the member axis first
    return jnp.where(improved.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)

  return jax.tree.map(select, params, best_params), jnp.where(improved, mse, best_mse), improved


def _require_optimiser_state(state: EnsembleState) -> None:
  """Training needs ``state.opt_state``; a ``for_inference()`` state has none."""
  if state.opt_state is None:
    raise ValueError("state.opt_state is None (EnsembleState.for_inference()): training needs "
                     "the optimiser state of init, fit or a checkpoint")


def _all_finite(tree) -> jax.Array:
  return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(tree)]))


def epistemic_variance(means: jax.Array) -> jax.Array:
  """Eq. (6): unbiased variance over members (axis 0, B - 1 denominator) of the member means."""
  return jnp.var(means, axis=0, ddof=1)


def total_variance(means: jax.Array, variances: jax.Array) -> jax.Array:
  """Predictive variance of the equal-weight mixture of the members' Gaussians (law of total
  variance): mean aleatoric variance + (biased) spread of the means. Inputs (B, ..., d)."""
  return jnp.mean(variances, axis=0) + jnp.var(means, axis=0)
