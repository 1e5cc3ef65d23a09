"""Deep MPVIC (the paper's Algorithm 2): CEM over stiffness sequences through a learned model.

At each 10 Hz step the planner samples stiffness sequences K_{t:t+H} (``cem``), rolls each through
the model from the current state s_t with the sensed force f_t and the target s_r held (or given per
step), scores them with a cost, and applies the first stiffness of the refined mean.

Propagation (``PlannerConfig.propagation``):
  * ``'ts_inf'`` (PETS TS-inf): ``particles`` P rollouts per sequence, each bound to one ensemble
    member for the whole horizon, the next state sampled from that member's Gaussian; a sequence
    costs the mean over its particles. If B divides P each sequence gets P/B particles of every
    member; otherwise (e.g. P = 1) the population x P particles are dealt to the members in
    turn (member q // n holds particle q, which follows sequence q mod population; n =
    population x P / B, so B must divide population x P). Each member evaluates only its own
    particles. The whole horizon is rolled out first (``rollout_ts_inf``: one kernel with a
    'bf16-fused' ensemble on a GPU), then every step is costed.
  * ``'mean'``: one rollout per sequence on the mean of the members' predictions; every member
    evaluates every sequence, so the step also yields the ensemble's epistemic variance (eq. (6)),
    which the exploration cost maximises (Algorithm 1).

Costs are plain functions ``cost(params, step: StepInfo) -> (...)`` of one predicted step
(``planning.costs``, whose names this module re-exports: ``mpc.tracking_cost`` is eq. (7),
``mpc.exploration_cost`` Algorithm 1's; how to write one is there).

A model is any object with ``num_members`` and ``predict(model_params, x, per_member)`` returning
per-member (mean, var) of Δs like ``ProbabilisticEnsemble.predict``
(``analytic.IdealImpedanceModel`` is one with a known closed form). A model whose
``takes_prev_stiffness`` is true also reads K_prev, the stiffness of the step before
(``dataset.model_inputs``): each rollout step gets the sequence's previous step, its first step
the stiffness acting now (``plan``'s ``last_stiffness``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from mpvic_jax import sharding
from mpvic_jax._checks import require_positive_int
from mpvic_jax.model.dataset import model_inputs
from mpvic_jax.model.ensemble import epistemic_variance
from mpvic_jax.planning import cem
from mpvic_jax.planning.costs import (  # noqa: F401  (re-exported: mpc.tracking_cost etc.)
  ExplorationCostParams,
  StepInfo,
  TrackingCostParams,
  exploration_cost,
  tracking_cost,
)

PROPAGATIONS = ("ts_inf", "mean")
APPLY_MODES = ("mean", "best")


def check_propagation(propagation: str) -> None:
  """Raises ``ValueError`` unless ``propagation`` is one of ``PROPAGATIONS``."""
  if propagation not in PROPAGATIONS:
    raise ValueError(f"propagation={propagation!r} must be one of {PROPAGATIONS}")


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
  """Static planner settings.

  Attributes:
    cem: ``cem.CEMConfig`` (bounds are the stiffness range, N/m; ``fixed`` holds axes).
    particles: P, TS-inf particles per sequence (ignored by 'mean').
    propagation: 'ts_inf' or 'mean' (see the module doc).
    apply: 'mean' applies the first step of the refined CEM mean (PETS, the default); 'best' the
      first step of the cheapest sequence sampled. The mean of the elites of a two-sided objective
      (the exploration cost is high at both stiffness extremes) lands between the modes; 'best'
      keeps to one of them.
  """
  cem: cem.CEMConfig = cem.CEMConfig.simulation()
  particles: int = 20
  propagation: str = "ts_inf"
  apply: str = "mean"

  def __post_init__(self):
    if not isinstance(self.cem, cem.CEMConfig):
      raise ValueError(f"cem={self.cem!r} must be a cem.CEMConfig")
    require_positive_int("particles", self.particles)
    check_propagation(self.propagation)
    if self.apply not in APPLY_MODES:
      raise ValueError(f"apply={self.apply!r} must be one of {APPLY_MODES}")
    if self.cem.action_dim != 3:
      raise ValueError(f"cem bounds have {self.cem.action_dim} axes; stiffness has 3")


class PlanState(NamedTuple):
  """Carried between plans of one robot: the CEM mean of the last plan, (H, 3), N/m."""
  mean: jax.Array


class PlanInfo(NamedTuple):
  """Diagnostics of one plan (add leading axes for a batch)."""
  nonfinite_costs: jax.Array  # sequences whose cost was not finite, summed over iterations
  best_cost: jax.Array
  elite_cost: jax.Array
  plan: jax.Array  # (H, 3) the refined mean sequence


class MPVICPlanner:
  """Deep MPVIC: ``init() -> PlanState`` and ``plan(...) -> (K_t, PlanState, PlanInfo)``.

  ``particle_devices`` (optional): split every plan's rollouts over these JAX devices, the
  TS-inf particles of each member ('ts_inf') or the sequences ('mean'), XLA partitioning the
  rollout (GSPMD); the plan's numbers are one device's up to float rounding. Meant for one plan
  on a multi-core CPU started with one JAX device per core (``sharding.start_cpu_devices()``
  before JAX starts): each core then rolls out its share on its own, which beat XLA's threads
  of one device on the 2-core machine (docs/journal/speed.md, "One JAX device per CPU core"). The
  rows split (population x particles / members, or the population) must divide evenly; not with a
  'bf16-fused' model (XLA cannot partition its kernel) nor with ``plan_batch(devices=...)``.
  """

  def __init__(self, model, cost_fn: Callable[[Any, StepInfo], jax.Array],
               config: PlannerConfig = PlannerConfig(), particle_devices: list | None = None):
    self.model, self.cost_fn, self.config = model, cost_fn, config
    b = model.num_members
    total = config.cem.population * config.particles
    if config.propagation == "ts_inf" and config.particles % b:
      if total % b:
        raise ValueError(f"population x particles = {config.cem.population} x {config.particles}"
                         f" = {total} must be divisible by the model's {b} members for 'ts_inf'")
    if cost_fn is exploration_cost and config.propagation != "mean":
      raise ValueError("exploration_cost needs propagation='mean'")
    self.takes_prev = bool(getattr(model, "takes_prev_stiffness", False))
    devices = list(particle_devices or [])
    self.particle_devices = devices if len(devices) > 1 else None  # one device: nothing to split
    if self.particle_devices is not None:
      if getattr(model, "fused", False):
        raise ValueError("particle_devices: a 'bf16-fused' model's rollout kernel cannot be "
                         "partitioned; use another precision or plan_batch(devices=...)")
      if config.propagation == "ts_inf":
        sharding.check_divisible(total // b, len(self.particle_devices),
                                 "particles per member (population x particles / members)")
      else:
        sharding.check_divisible(config.cem.population, len(self.particle_devices),
                                 "population")

  def _split(self, array: jax.Array, axis: int | None) -> jax.Array:
    """``array`` split along ``axis`` over ``particle_devices``, or whole on each of them if
    ``axis`` is None (unchanged without them)."""
    if self.particle_devices is None:
      return array
    return jax.lax.with_sharding_constraint(
        array, sharding.axis_sharding(self.particle_devices, axis, array.ndim))

  def init(self, stiffness: jax.Array | None = None) -> PlanState:
    """The state before a robot's first plan: the CEM mean at ``stiffness`` (3,) N/m (the one
    acting now; clipped to the bounds) or, None, the middle of the bounds (PETS)."""
    return PlanState(cem.init(self.config.cem, stiffness).mean)

  def flops_per_plan(self, forward_flops_all_members: int) -> int:
    """Model FLOPs of one plan, given the FLOPs of one input through all members."""
    c = self.config
    evaluations = c.cem.iterations * c.cem.population * c.cem.horizon
    if c.propagation == "mean":
      return evaluations * forward_flops_all_members
    return evaluations * c.particles * forward_flops_all_members // self.model.num_members

  def _horizon_inputs(self, force, target):
    h = self.config.cem.horizon
    force = jnp.broadcast_to(jnp.asarray(force, jnp.float32), (h, 3))
    target = jnp.broadcast_to(jnp.asarray(target, jnp.float32), (h, 3))
    return force, target

  def noise_shape(self, population: int | None = None) -> tuple[int, int, int, int]:
    """(H, B, n, 6): the TS-inf particles' standard normals of one cost evaluation of
    ``population`` sequences (default: the CEM's population); n = population x particles / B,
    each member's particles."""
    c, b = self.config, self.model.num_members
    population = c.cem.population if population is None else population
    return (c.cem.horizon, b, population * c.particles // b, 6)

  def _last(self, last_stiffness):
    """The stiffness acting now (3,) float32, which a K_prev model's first step reads; None for
    a model that reads none."""
    if not self.takes_prev:
      return None
    if last_stiffness is None:
      raise ValueError("this model takes K_prev (input_dim 18): pass last_stiffness, the "
                       "stiffness (3,) N/m acting now")
    return jnp.asarray(last_stiffness, jnp.float32)

  def sequence_costs(self, model_params, obs, force, target, cost_params, actions, key=None,
                     noise=None, last_stiffness=None):
    """Costs (population,) of ``actions`` (population, H, 3) from state ``obs`` (6,);
    force / target (3,) held or (H, 3) per step. TS-inf draws its particles' noise from ``key``
    unless given it as ``noise`` (``noise_shape()`` standard normals); 'mean' needs neither.
    ``last_stiffness`` (3,) N/m: the stiffness acting now (a K_prev model's; else ignored)."""
    force, target = self._horizon_inputs(force, target)
    last = self._last(last_stiffness)
    # Split rollouts: the sequences and their costs whole on every device, so that the CEM's
    # sampling and refit run whole on each (left to itself XLA partitions the elite ranking too:
    # ~7 small collectives an iteration, not one gather of the costs).
    actions = self._split(actions, None)
    if self.config.propagation == "mean":
      costs = self._costs_mean(model_params, obs, force, target, cost_params, actions, last)
    else:
      if noise is None:
        if key is None:
          raise ValueError("sequence_costs with propagation='ts_inf' needs a key or the noise")
        noise = cem.standard_normal(key, self.noise_shape(actions.shape[0]))
      costs = self._costs_ts_inf(model_params, obs, force, target, cost_params, actions, noise,
                                 last)
    return self._split(costs, None)

  def _costs_mean(self, model_params, obs, force, target, cost_params, actions, last=None):
    pop = actions.shape[0]

    def step(carry, inputs):
      (state, total), (k, prev, h) = carry, inputs
      x = model_inputs(state, k, jnp.broadcast_to(force[h], (pop, 3)),
                       jnp.broadcast_to(target[h], (pop, 3)),
                       prev_stiffness=prev if last is not None else None)
      means, _ = self.model.predict(model_params, x)  # (B, pop, 6)
      next_state = state + jnp.mean(means, axis=0)
      epistemic = epistemic_variance(means) if self.model.num_members > 1 else jnp.zeros_like(state)
      info = StepInfo(state, next_state, k, force[h], target[h], epistemic, h)
      return (next_state, total + self.cost_fn(cost_params, info)), None

    start = (self._split(jnp.broadcast_to(obs, (pop, 6)), 0), jnp.zeros(pop))
    # the sequences split as the scan's per-step inputs: a split of the closed-over actions
    # inside the step reached back into the CEM's refit (its ranking partitioned)
    if last is None:
      prevs = jnp.zeros((pop, actions.shape[1], 0))  # a scan input that carries nothing
    else:  # the sequence's previous step; the stiffness acting now first
      prevs = jnp.concatenate([jnp.broadcast_to(last, (pop, 1, 3)), actions[:, :-1]], axis=1)
    per_step = (self._split(jnp.swapaxes(actions, 0, 1), 1),
                self._split(jnp.swapaxes(prevs, 0, 1), 1), jnp.arange(self.config.cem.horizon))
    (_, total), _ = jax.lax.scan(step, start, per_step, unroll=self.config.cem.unroll_loops)
    return total

  def _costs_ts_inf(self, model_params, obs, force, target, cost_params, actions, noise,
                    last=None):
    pop, p, b = actions.shape[0], self.config.particles, self.model.num_members
    h, _, n, _ = self.noise_shape(pop)
    balanced = p % b == 0  # P/B particles of every member per sequence
    if balanced:  # particle j of every member follows sequence j // (P/B)
      k = jnp.broadcast_to(jnp.swapaxes(jnp.repeat(actions, p // b, axis=0), 0, 1)[:, None],
                           (h, b, n, 3))
    else:  # particle q = b n + j (member b's j-th) follows sequence q mod pop. The sequences are
      # iid samples, so dealing them in turn binds them to members as a random deal (PETS)
      # would, without its sort's gathers and scatters (docs/journal/speed.md, "One JAX device per
      # CPU
      # core").
      k = jnp.moveaxis(jnp.tile(actions, (p, 1, 1)).reshape(b, n, h, 3), 2, 0)  # (H, B, n, 3)
    noise = self._split(noise, 2)
    start, k = self._split(jnp.broadcast_to(obs, (b, n, 6)), 1), self._split(k, 2)
    prev = None
    if last is not None:  # each particle's previous step; the stiffness acting now first
      prev = jnp.concatenate([jnp.broadcast_to(last, (1, b, n, 3)), k[:-1]], axis=0)
    states = self.rollout_ts_inf(model_params, start, k, force[:, None, None],
                                 target[:, None, None], noise, prev)
    before = jnp.concatenate([start[None], states[:-1]], axis=0)

    def step_cost(before, after, k, force, target, step):
      return self.cost_fn(cost_params, StepInfo(before, after, k, force, target, None, step))

    total = jnp.sum(jax.vmap(step_cost)(before, states, k, force, target, jnp.arange(h)), axis=0)
    if balanced:
      return jnp.sum(total.reshape(b, pop, p // b), axis=(0, 2)) / p
    return jnp.sum(total.reshape(p, pop), axis=0) / p

  def rollout_ts_inf(self, model_params, obs, stiffness, force, target, noise,
                     prev_stiffness=None):
    """TS-inf propagation: member b carries its particles obs[b] (B, n, 6) for H steps, the next
    state sampled from its Gaussian: s' = s + μ_b + sqrt(var_b) ε.

    Args:
      stiffness: (H, B, n, 3) per step; force, target: the same or broadcastable to it (e.g.
        (H, 1, 1, 3), one per step for all particles); noise: (H, B, n, 6) standard normal ε;
      prev_stiffness: (H, B, n, 3) K_prev per step (a K_prev model's), or None.
    Returns:
      (H, B, n, 6) the state after each step. A model with a fused rollout (``fused``, e.g. a
      'bf16-fused' ``ProbabilisticEnsemble`` on a GPU) runs it as one kernel (a K_prev model
      steps through its fused ``predict`` instead: the kernel's rollout builds 15 inputs).
    """
    if getattr(self.model, "fused", False) and prev_stiffness is None:
      return self.model.fused_rollout(model_params, obs, stiffness, force, target, noise)
    if prev_stiffness is None:
      prev_stiffness = jnp.zeros((stiffness.shape[0], 0))  # a scan input that carries nothing

    def step(state, inputs):
      k, f, t, eps, prev = inputs
      f, t = jnp.broadcast_to(f, k.shape), jnp.broadcast_to(t, k.shape)
      x = model_inputs(state, k, f, t, prev_stiffness=prev if prev.shape[-1] else None)
      mean, var = self.model.predict(model_params, x, per_member=True)
      state = state + mean + jnp.sqrt(var) * eps
      return state, state

    _, states = jax.lax.scan(step, obs, (stiffness, force, target, noise, prev_stiffness),
                             unroll=self.config.cem.unroll_loops)
    return states

  def plan(self, model_params, plan_state: PlanState, obs, force, target, cost_params,
           key, last_stiffness=None) -> tuple[jax.Array, PlanState, PlanInfo]:
    """One MPC step for one robot.

    Args:
      model_params: the model's parameters (e.g. an ``EnsembleState``).
      plan_state: ``PlanState`` of the previous plan (or ``init()``).
      obs: (6,) current state; force: (3,) sensed force or (H, 3); target: (3,) or (H, 3).
      cost_params: pytree passed to the cost.
      key: PRNG key.
      last_stiffness: (3,) N/m acting now (what the robot was last given): a K_prev model's
        first rollout step reads it (required then; ignored by other models).
    Returns:
      (stiffness (3,) N/m to apply now, next PlanState (warm start), PlanInfo).
    """
    c = self.config.cem
    start = cem.CEMState(plan_state.mean, cem.init(c).std)
    if self.config.propagation == "ts_inf":
      # every iteration's particle noise in one draw, not one per iteration: on a GPU a draw is
      # a kernel of its own, and a single plan's launch time grows with its kernels
      # (docs/journal/speed.md, "Where the host time of a single plan goes")
      key, key_noise = jax.random.split(key)
      noise = cem.standard_normal(key_noise, (c.iterations,) + self.noise_shape())
      cost = lambda actions, noise: self.sequence_costs(model_params, obs, force, target,
                                                        cost_params, actions, noise=noise,
                                                        last_stiffness=last_stiffness)
    else:
      noise = None
      cost = lambda actions, k: self.sequence_costs(model_params, obs, force, target, cost_params,
                                                    actions, k, last_stiffness=last_stiffness)
    refined, info = cem.optimise(c, start, cost, key, noise)
    next_state = PlanState(cem.shift(c, refined).mean)
    chosen = refined.mean[0] if self.config.apply == "mean" else info.best_actions[0]
    return chosen, next_state, PlanInfo(info.nonfinite_costs, info.best_cost,
                                                 info.elite_cost, refined.mean)

  def plan_batch(self, model_params, plan_state, obs, force, target, cost_params, key,
                 devices: list | None = None, last_stiffness=None):
    """``plan`` for N robots: plan_state/obs/force/target (and last_stiffness, where given)
    with a leading N axis, one model and
    cost_params for all; key is split per robot. ``devices`` (static): split the robots over
    these JAX devices, each planning its own share (``sharding.map_batch``; N divisible by their
    count; the arrays best already split so, ``sharding.split_batch``): the numbers of one
    device, and a 'bf16-fused' model's kernels run per device (XLA cannot partition them)."""
    if devices is not None:  # before tracing the plan
      if self.particle_devices is not None:
        raise ValueError("plan_batch(devices=...) maps whole plans over devices; this planner "
                         "already splits each plan over its particle_devices")
      sharding.check_divisible(obs.shape[0], len(devices), "robots (obs.shape[0])")
    keys = jax.random.split(key, obs.shape[0])
    args = (model_params, plan_state, obs, force, target, cost_params, keys)
    batched = (False, True, True, True, True, False, True)
    if last_stiffness is not None:
      args, batched = (*args, last_stiffness), (*batched, True)
    plan_all = jax.vmap(self.plan, in_axes=tuple(0 if b else None for b in batched))
    if devices is not None:
      plan_all = sharding.map_batch(plan_all, devices, batched)
    return plan_all(*args)
