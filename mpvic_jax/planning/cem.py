"""Cross-entropy method (CEM) over bounded action sequences, as pure functions.

``optimise(config, state, cost_fn, key, cost_inputs=None)`` refines a sampling distribution over
action sequences (H, A) in ``config.iterations`` CEM iterations (one ``lax.scan``): sample
``population`` sequences from a truncated normal within the per-axis bounds, score them with
``cost_fn`` in one batched call, keep the ``elites`` cheapest, and move the mean and variance
toward the elites' with smoothing ``alpha``: ``mean <- alpha mean + (1 - alpha) elite_mean``
(same for the variance; the PETS convention, so the paper's "learning rate 0.1" is alpha = 0.1).
Non-finite costs rank last (+inf, never elite) and are counted. The iteration is the
ask / tell pair (evosax's shape): ``sample`` or ``sample_from_uniform`` asks for a population,
``tell`` refits to its costs; ``optimise`` is a scan over them.

Bounds. ``bound_handling='cap'`` is PETS's sampler: a normal truncated at ±2σ with σ capped by half
the distance from the mean to the nearer bound. Its σ collapses to 0 when the mean reaches a
bound, so a plan whose optimum is K_min (an arm at rest) can never leave it again once warm started
there. The default ``'truncate'`` instead truncates the normal at ±2σ *and* at the bounds, so the
distribution stays one-sided but alive at a bound. Both keep every sample within the bounds.
Which planner uses which, and why, is said where it is chosen (``presets.TASK_BOUND_HANDLING``,
``jobs.robot_tasks.ROBOT_PLANNER``).

Warm start (``shift``): the next plan starts from the previous mean shifted by one step, the last
step filled with the middle of the bounds (PETS) or the plan's own last step (``shift_fill``),
and the initial variance.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import platform as platform_lib
from mpvic_jax._checks import require_positive_int

BOUND_HANDLING = ("truncate", "cap")
SHIFT_FILLS = ("middle", "last")


def check_bound_handling(bound_handling: str) -> None:
  """Raises ``ValueError`` unless ``bound_handling`` is one of ``BOUND_HANDLING``."""
  if bound_handling not in BOUND_HANDLING:
    raise ValueError(f"bound_handling={bound_handling!r} must be one of {BOUND_HANDLING}")


_SQRT2 = math.sqrt(2.0)

# Giles (2011), "Approximating the erfinv function", single precision: the polynomials XLA's own
# erf_inv (``jax.scipy.special.erfinv``, ``jax.random.normal``) evaluates.
_ERFINV_CENTRAL = (2.81022636e-08, 3.43273939e-07, -3.5233877e-06, -4.39150654e-06,
                   0.00021858087, -0.00125372503, -0.00417768164, 0.246640727, 1.50140941)
_ERFINV_TAIL = (-0.000200214257, 0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
                -0.0076224613, 0.00943887047, 1.00167406, 2.83297682)


def _horner(coefficients: tuple[float, ...], x: jax.Array) -> jax.Array:
  result = jnp.full_like(x, coefficients[0])
  for c in coefficients[1:]:
    result = result * x + c
  return result


def erfinv(x: jax.Array) -> jax.Array:
  """The inverse error function of float32 ``x`` in the open interval (-1, 1), elementwise.

  XLA's polynomials, but with w = -log((1 - x)(1 + x)) where XLA takes -log1p(-x²): both
  factors are exact near |x| = 1, so the tails are more accurate (tested against a float64
  reference), and it avoids log1p, whose XLA CPU code is scalar at the optimisation level
  ``mpvic_jax`` sets (as for ``layers.softplus``).
  """
  w = -jnp.log((1.0 - x) * (1.0 + x))
  central = _horner(_ERFINV_CENTRAL, w - 2.5)
  tail = _horner(_ERFINV_TAIL, jnp.sqrt(jnp.maximum(w, 5.0)) - 3.0)
  return jnp.where(w < 5.0, central, tail) * x


def standard_normal(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
  """float32 standard normals of ``shape``: ``jax.random.normal``'s transform (sqrt(2) erfinv of
  a uniform in (-1, 1)) through ``erfinv``."""
  lower = float(np.nextafter(np.float32(-1.0), np.float32(0.0)))
  return _SQRT2 * erfinv(jax.random.uniform(key, shape, jnp.float32, lower, 1.0))


@dataclasses.dataclass(frozen=True)
class CEMConfig:
  """Static CEM settings (validated on construction).

  Attributes:
    population: sequences sampled per iteration.
    elites: cheapest sequences refitted to (<= population).
    alpha: smoothing, weight of the old mean/variance in [0, 1).
    iterations: CEM iterations per plan.
    horizon: H, steps per sequence.
    lower, upper: per-axis action bounds (A,), finite, lower <= upper (N/m for stiffness).
    fixed: per-axis value to hold instead of optimising (None = optimised); within the bounds.
    initial_std: per-axis initial standard deviation; None = (upper - lower) / 4 (PETS).
    bound_handling: 'truncate' (default) or 'cap'; see the module doc.
    shift_fill: what ``shift`` puts in the warm start's new last step: 'middle' of the bounds
      (PETS's), or 'last', the plan's own last step again (so a plan that settled at rest on a
      compliant K keeps it as the horizon moves on).
    unroll: unroll the iteration loop (and the planner's horizon loop) into straight-line code;
      None = unroll on accelerators, not on CPU. On a GPU this removes a device-to-host round
      trip per loop iteration (XLA checks a while loop's condition on the host); on the CPU it
      only lengthens compile time.
  """
  population: int = 200
  elites: int = 40
  alpha: float = 0.1
  iterations: int = 10
  horizon: int = 5
  lower: tuple[float, ...] = (0.0, 0.0, 0.0)
  upper: tuple[float, ...] = (3000.0, 3000.0, 3000.0)
  fixed: tuple[float | None, ...] | None = None
  initial_std: tuple[float, ...] | None = None
  bound_handling: str = "truncate"
  shift_fill: str = "middle"
  unroll: bool | None = None

  def __post_init__(self):
    for name in ("population", "elites", "iterations", "horizon"):
      require_positive_int(name, getattr(self, name))
    if self.elites > self.population:
      raise ValueError(f"elites={self.elites} must be <= population={self.population}")
    if not (isinstance(self.alpha, (int, float)) and 0.0 <= self.alpha < 1.0):
      raise ValueError(f"alpha={self.alpha!r} must be a number in [0, 1)")
    lower, upper = tuple(self.lower), tuple(self.upper)
    if not lower or len(lower) != len(upper):
      raise ValueError(f"lower={self.lower} and upper={self.upper} must be non-empty and of one "
                       f"length")
    for i, (lo, hi) in enumerate(zip(lower, upper)):
      if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"bounds of axis {i} must be finite, got lower={lo}, upper={hi}")
      if lo > hi:
        raise ValueError(f"lower[{i}]={lo} must be <= upper[{i}]={hi}")
    if self.fixed is not None:
      if len(self.fixed) != len(lower):
        raise ValueError(f"fixed={self.fixed} must have one entry (value or None) per axis "
                         f"({len(lower)})")
      for i, value in enumerate(self.fixed):
        if value is not None and not (math.isfinite(value) and lower[i] <= value <= upper[i]):
          raise ValueError(f"fixed[{i}]={value} must be finite and within [{lower[i]}, {upper[i]}]")
    if self.initial_std is not None:
      if len(self.initial_std) != len(lower) or not all(
          math.isfinite(s) and s > 0 for s in self.initial_std):
        raise ValueError(f"initial_std={self.initial_std} must be {len(lower)} finite numbers > 0")
    check_bound_handling(self.bound_handling)
    if self.shift_fill not in SHIFT_FILLS:
      raise ValueError(f"shift_fill={self.shift_fill!r} must be one of {SHIFT_FILLS}")

  @property
  def unroll_loops(self) -> bool:
    return (not platform_lib.is_cpu()) if self.unroll is None else bool(self.unroll)

  @property
  def action_dim(self) -> int:
    return len(self.lower)

  @classmethod
  def simulation(cls, **overrides) -> "CEMConfig":
    """The paper's simulation preset: population 200, elites 40, alpha 0.1, 10 iterations, H 5."""
    return cls(**{**dict(population=200, elites=40, alpha=0.1, iterations=10, horizon=5),
                  **overrides})

  @classmethod
  def real_robot(cls, **overrides) -> "CEMConfig":
    """The paper's real-robot preset: population 64, elites 32, alpha 0.5, 5 iterations, H 5."""
    return cls(**{**dict(population=64, elites=32, alpha=0.5, iterations=5, horizon=5),
                  **overrides})


class CEMState(NamedTuple):
  """Sampling distribution: mean and std, each (H, A)."""
  mean: jax.Array
  std: jax.Array


def _bounds(config: CEMConfig):
  return jnp.asarray(config.lower, jnp.float32), jnp.asarray(config.upper, jnp.float32)


def _fixed_mask(config: CEMConfig):
  """(A,) bool mask of fixed axes and (A,) their values (0 where free)."""
  fixed = config.fixed or (None,) * config.action_dim
  mask = jnp.asarray([v is not None for v in fixed])
  values = jnp.asarray([0.0 if v is None else v for v in fixed], jnp.float32)
  return mask, values


def init(config: CEMConfig, mean: jax.Array | None = None) -> CEMState:
  """Mean at the middle of the bounds, or at ``mean`` (A,) clipped to them (the action acting
  now, so the first plan starts from it), fixed axes at their value; initial std."""
  lower, upper = _bounds(config)
  std = (upper - lower) / 4.0 if config.initial_std is None else jnp.asarray(config.initial_std,
                                                                               jnp.float32)
  mask, values = _fixed_mask(config)
  start = (lower + upper) / 2.0 if mean is None else jnp.clip(jnp.asarray(mean, jnp.float32),
                                                                lower, upper)
  mean = jnp.where(mask, values, start)
  shape = (config.horizon, config.action_dim)
  return CEMState(jnp.broadcast_to(mean, shape), jnp.broadcast_to(jnp.where(mask, 0.0, std), shape))


def shift(config: CEMConfig, state: CEMState) -> CEMState:
  """Warm start for the next step: mean shifted by one step (its new last step by
  ``config.shift_fill``: the middle of the bounds, or the last step again), std reset."""
  fresh = init(config)
  fill = state.mean[-1:] if config.shift_fill == "last" else fresh.mean[-1:]
  return CEMState(jnp.concatenate([state.mean[1:], fill], axis=0), fresh.std)


def sample(config: CEMConfig, state: CEMState, key: jax.Array) -> jax.Array:
  """(population, H, A) sequences within the bounds."""
  uniform = jax.random.uniform(key, (config.population, config.horizon, config.action_dim))
  return sample_from_uniform(config, state, uniform)


def sample_from_uniform(config: CEMConfig, state: CEMState, uniform: jax.Array) -> jax.Array:
  """``sample`` given its random numbers: ``uniform`` (population, H, A) in [0, 1), mapped to
  standard normals truncated to the sampling window by the inverse CDF (the same transform as
  ``jax.random.truncated_normal``), so ``optimise`` draws every iteration's numbers at once."""
  lower, upper = _bounds(config)
  mean = jnp.clip(state.mean, lower, upper)
  if config.bound_handling == "cap":
    std = jnp.minimum(state.std, jnp.minimum(mean - lower, upper - mean) / 2.0)
    lo, hi = jnp.full_like(std, -2.0), jnp.full_like(std, 2.0)
  else:
    std = state.std
    safe = jnp.where(std > 0, std, 1.0)
    lo = jnp.where(std > 0, jnp.maximum(-2.0, (lower - mean) / safe), 0.0)
    hi = jnp.where(std > 0, jnp.minimum(2.0, (upper - mean) / safe), 0.0)
  cdf_lo, cdf_hi = jax.scipy.special.erf(lo / _SQRT2), jax.scipy.special.erf(hi / _SQRT2)
  unit = _SQRT2 * erfinv(cdf_lo + (cdf_hi - cdf_lo) * uniform)
  unit = jnp.where(std > 0, jnp.clip(unit, lo, hi), 0.0)
  mask, values = _fixed_mask(config)
  return jnp.where(mask, values, jnp.clip(mean + std * unit, lower, upper))


# Up to this population the elites are found by ranks, above it by a sort (``select``).
RANK_SELECTION_MAX_POPULATION = 1024


def select(costs: jax.Array, elites: int) -> tuple[jax.Array, jax.Array]:
  """(is_elite, is_best), each (population,) bool: which of ``costs`` (population,) are the
  ``elites`` lowest, and which one is the lowest, ties going to the lower index as
  ``jax.lax.top_k`` and ``jnp.argmin`` break them (so exactly ``elites`` and one are True; the
  best is an elite).

  Up to ``RANK_SELECTION_MAX_POPULATION`` by each cost's rank (how many costs sort before it: a
  population² comparison that XLA fuses with its sum), above it by ``top_k``. On a GPU ``top_k``
  of a few hundred costs is a sort kernel and a copy of its own in every iteration, and
  a single plan's launch time grows with its kernels (docs/journal/speed.md, "Where the host time of
  a single plan goes")."""
  population = costs.shape[-1]
  index = jnp.arange(population)
  if population > RANK_SELECTION_MAX_POPULATION:
    # top_k orders -0.0 below +0.0 (a total order); the ranks, as numpy, count them equal
    _, chosen = jax.lax.top_k(-jnp.where(costs == 0, 0.0, costs), elites)
    return jnp.zeros(population, bool).at[chosen].set(True), index == chosen[0]
  before = (costs[None, :] < costs[:, None]) | (
      (costs[None, :] == costs[:, None]) & (index[None, :] < index[:, None]))
  rank = jnp.sum(before, axis=1)
  return rank < elites, rank == 0


class CEMInfo(NamedTuple):
  """Per-plan diagnostics (scalars unless stated)."""
  nonfinite_costs: jax.Array  # samples whose cost was not finite, summed over iterations
  best_cost: jax.Array  # lowest finite cost seen (inf if none)
  best_actions: jax.Array  # (H, A) the sequence that had it
  elite_cost: jax.Array  # mean cost of the last iteration's elites
  final_std: jax.Array  # (H, A) std after the last iteration


class CEMRecord(NamedTuple):
  """What ``tell`` keeps across iterations: the lowest finite cost seen (inf if none), the
  (H, A) sequence that had it, and the non-finite costs counted so far (int32)."""
  best_cost: jax.Array
  best_actions: jax.Array
  nonfinite: jax.Array


def start_record(state: CEMState) -> CEMRecord:
  """The record before the first iteration (no cost seen)."""
  return CEMRecord(jnp.asarray(jnp.inf, jnp.float32), state.mean, jnp.zeros((), jnp.int32))


def tell(config: CEMConfig, state: CEMState, actions: jax.Array, costs: jax.Array,
         record: CEMRecord) -> tuple[CEMState, CEMRecord, jax.Array]:
  """One refit: the distribution moved toward the ``elites`` cheapest of ``actions``
  (population, H, A) by their ``costs`` (population,) (non-finite costs never elite), smoothed
  by ``alpha``, fixed axes held. Returns (new state, record updated with this population's best,
  the elites' mean cost). ``sample`` / ``sample_from_uniform`` is the matching ask."""
  mask, values = _fixed_mask(config)
  lower, upper = _bounds(config)
  finite = jnp.isfinite(costs)
  costs = jnp.where(finite, costs, jnp.inf)
  is_elite, is_best = select(costs, config.elites)
  # Everything the refit and the record need in one reduction over the population (one kernel
  # on a GPU, not one for each sum, the argmin and the best sequence's gather): the elites'
  # sums of d and d² about the sampling mean (so E[d²] - E[d]² does not cancel: the samples lie
  # within a few std of it) and of their costs, and the best sequence and its cost (a sum
  # with one weight 1). Non-elite costs are zeroed first: 0 x inf would be NaN.
  pop, cells = config.population, config.horizon * config.action_dim
  offset = (actions - state.mean).reshape(pop, cells)
  columns = jnp.concatenate([offset, offset ** 2, actions.reshape(pop, cells),
                             jnp.where(is_elite, costs, 0.0)[:, None]], axis=1)
  weights = jnp.stack([is_elite, is_best]).astype(columns.dtype)  # (2, population)
  sums = jnp.sum(weights[:, :, None] * columns[None], axis=1)  # (2, 3 cells + 1)
  shift = sums[0, :cells].reshape(state.mean.shape) / config.elites
  elite_mean = state.mean + shift
  elite_var = jnp.maximum(sums[0, cells:2 * cells].reshape(state.mean.shape) / config.elites
                          - shift ** 2, 0.0)
  new_mean = config.alpha * state.mean + (1 - config.alpha) * elite_mean
  new_mean = jnp.where(mask, values, jnp.clip(new_mean, lower, upper))  # exact under rounding
  new_var = config.alpha * state.std ** 2 + (1 - config.alpha) * elite_var
  new_std = jnp.where(mask, 0.0, jnp.sqrt(new_var))
  cheapest_cost = sums[1, -1]
  better = cheapest_cost < record.best_cost
  record = CEMRecord(jnp.where(better, cheapest_cost, record.best_cost),
                     jnp.where(better, sums[1, 2 * cells:3 * cells].reshape(state.mean.shape),
                               record.best_actions),
                     record.nonfinite + jnp.sum(~finite).astype(jnp.int32))
  return CEMState(new_mean, new_std), record, sums[0, -1] / config.elites


def optimise(config: CEMConfig, state: CEMState, cost_fn: Callable[[jax.Array, Any], jax.Array],
             key: jax.Array, cost_inputs: Any = None) -> tuple[CEMState, CEMInfo]:
  """Runs the CEM iterations: a ``lax.scan`` of ask (``sample_from_uniform``), cost, ``tell``.

  Args:
    config: static settings.
    state: starting distribution (``init`` or ``shift`` of the previous plan's).
    cost_fn: ``cost_fn(actions (population, H, A), inputs) -> (population,)`` costs (lower is
      better); ``inputs`` is this iteration's slice of ``cost_inputs``, or a PRNG key.
    key: PRNG key (the sampling's random numbers, and the cost's keys without ``cost_inputs``).
    cost_inputs: optional pytree with a leading ``iterations`` axis, one slice per iteration for
      ``cost_fn`` (e.g. the random numbers of every iteration drawn at once, as
      ``mpc.MPVICPlanner.plan`` does); None: a PRNG key per iteration.
  Returns:
    (refined distribution, ``CEMInfo``).
  """
  if cost_inputs is not None:
    leading = {np.shape(leaf)[0] if np.ndim(leaf) else None
               for leaf in jax.tree.leaves(cost_inputs)}
    if leading != {config.iterations}:
      raise ValueError(f"cost_inputs: every leaf needs a leading axis of iterations="
                       f"{config.iterations}, got leading sizes {sorted(leading, key=str)}")
  mask, values = _fixed_mask(config)
  lower, upper = _bounds(config)
  state = CEMState(jnp.where(mask, values, jnp.clip(state.mean, lower, upper)), state.std)
  # Every iteration's random numbers in two draws, not two per iteration: on a GPU a draw can be
  # a kernel of its own, and a single plan's launch time grows with its kernels
  # (docs/journal/speed.md,
  # "Where the host time of a single plan goes").
  key_sample, key_cost = jax.random.split(key)
  uniforms = jax.random.uniform(
      key_sample, (config.iterations, config.population, config.horizon, config.action_dim))

  def iteration(carry, inputs):  # ask, cost, tell
    state, record = carry
    uniform, cost_input = inputs
    actions = sample_from_uniform(config, state, uniform)
    state, record, elite_cost = tell(config, state, actions, cost_fn(actions, cost_input), record)
    return (state, record), elite_cost

  (state, (best_cost, best_actions, nonfinite)), elite_costs = jax.lax.scan(
      iteration, (state, start_record(state)),
      (uniforms, jax.random.split(key_cost, config.iterations)
       if cost_inputs is None else cost_inputs),
      unroll=config.unroll_loops)
  return state, CEMInfo(nonfinite, best_cost, best_actions, elite_costs[-1], state.std)
