"""The one episode runner: a controller on a task's trials, every trial vmapped, its steps a
``lax.scan``, all in the caller's jit.

``rollout(task_env, act, states, controls, steps)`` steps each trial ``steps`` times; at each step
``act(state, control) -> (stiffness (3,) N/m, control, nonfinite_costs)`` chooses the stiffness
from the task state and the controller's own state (``control``: a planner's warm start and key,
a policy's key, a fixed stiffness schedule). What each step keeps is ``step_record``'s dict, so
every controller's episodes (deep MPVIC, a policy, random stiffness) are summarised, plotted and
turned into model transitions (``transitions``) alike. ``run_mpvic`` / ``mpvic_steps`` (deep
MPVIC), ``run_policy`` (any ``policy(obs, key) -> action``, e.g. SAC's) and
``run_stiffness`` (a given schedule: the main job's held-out sets) are that runner.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mpvic_jax._checks import require_positive_int
from mpvic_jax.planning import mpc
from mpvic_jax.sim.env import Transition
from mpvic_jax.tasks.env import TaskEnv

# act(state, control) -> (stiffness (3,) N/m, control, nonfinite_costs int32)
Act = Callable[[State, Any], tuple[jax.Array, Any, jax.Array]]


def step_record(task_env: TaskEnv, state: State, nonfinite_costs: jax.Array) -> dict:
  """What a controller's episode keeps of each step: every ``metrics`` entry, ``reward``,
  ``obs`` (12,), ``qpos`` (nq,) and the plan's ``nonfinite_costs``."""
  return {**state.metrics, "reward": state.reward, "obs": state.obs,
          "qpos": task_env.robot.physics.qpos(state.pipeline_state.physics),
          "nonfinite_costs": nonfinite_costs}


def rollout(task_env: TaskEnv, act: Act, states: State, controls, steps: int):
  """``steps`` (static) steps of every trial (leading axis of ``states`` and ``controls``).

  Returns (states, controls, dict of (steps, trials, ...) arrays: ``step_record`` after each
  step, and ``prev_stiffness`` (3,) N/m, the stiffness the controller held before it). Chunks
  give the same numbers as one call over all steps."""
  def trial(state, control):
    def step(carry, _):
      state, control = carry
      stiffness, control, nonfinite = act(state, control)
      before = state
      state = task_env.step_stiffness(state, stiffness)
      record = step_record(task_env, state, nonfinite)
      applied = jnp.stack([record[f"stiffness_{a}"] for a in "xyz"], axis=-1)
      prev = task_env.robot.previous_stiffness(before.pipeline_state, applied)
      return (state, control), {**record, "prev_stiffness": prev}

    (state, control), out = jax.lax.scan(step, (state, control), None, length=steps)
    return state, control, out

  states, controls, out = jax.vmap(trial)(states, controls)
  return states, controls, jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), out)


def transitions(starts: jax.Array, out: dict[str, jax.Array]) -> Transition:
  """The model transitions (steps, trials) of ``rollout``'s records ``out`` from the trials'
  first observations ``starts`` (trials, 12): (s, K, f, s_r) before each step, s after it (K as
  applied: a task may hold an axis); a diverged step is invalid."""
  after = out["obs"]
  before = jnp.concatenate([starts[None], after[:-1]], axis=0)
  stiffness = jnp.stack([out[f"stiffness_{a}"] for a in "xyz"], axis=-1)
  return Transition(obs=before[..., :6], stiffness=stiffness, force=before[..., 6:9],
                    target=before[..., 9:12], next_obs=after[..., :6],
                    valid=out["diverged"] == 0, saturation=jnp.zeros(out["diverged"].shape),
                    prev_stiffness=out["prev_stiffness"])


class MPVICCarry(NamedTuple):
  """Deep MPVIC's loop state over a batch of trials (leading axis: trials)."""
  state: State  # the task state of each trial
  plan_state: mpc.PlanState  # the planner's warm start of each trial
  plan_key: jax.Array  # each trial's planning key; step t plans with fold_in(plan_key, t)


def mpvic_start(task_env: TaskEnv, planner: mpc.MPVICPlanner, trials: int,
                key: jax.Array, start_stiffness: float | None = None) -> MPVICCarry:
  """``trials`` episodes at their start: trial i resets from the i-th split of ``key``; the
  first plan's CEM mean at ``start_stiffness`` N/m on every free axis (None: the middle of the
  bounds; ``MPVICPlanner.init``)."""
  require_positive_int("trials", trials)
  k_reset, k_plan = jax.random.split(key)
  states = jax.vmap(task_env.reset)(jax.random.split(k_reset, trials))
  first = planner.init(None if start_stiffness is None else jnp.full(3, start_stiffness))
  plan_states = jax.tree.map(lambda a: jnp.broadcast_to(a, (trials, *a.shape)), first)
  return MPVICCarry(states, plan_states, jax.random.split(k_plan, trials))


def with_cost_params(state: State, cost_params: mpc.TrackingCostParams) -> State:
  """``state`` (any leading batch axes) with the reward's cost weights replaced by
  ``cost_params`` (scalars, broadcast over the batch)."""
  task = state.info["task"]
  new = jax.tree.map(lambda o, v: jnp.broadcast_to(jnp.asarray(v, jnp.float32), jnp.shape(o)),
                     task.cost_params, cost_params)
  return state.replace(info={**state.info, "task": task.replace(cost_params=new)})


def mpvic_steps(task_env: TaskEnv, planner: mpc.MPVICPlanner, model_state, cost_params,
                carry: MPVICCarry, steps: int) -> tuple[MPVICCarry, dict[str, jax.Array]]:
  """``steps`` (static) deep-MPVIC steps of every trial (``rollout`` with the planner).

  Args:
    planner: an ``MPVICPlanner`` whose cost takes ``cost_params`` (e.g. ``mpc.tracking_cost``).
    model_state: the model's parameters (e.g. the ``EnsembleState`` of an exploration run).
  Returns:
    (carry, ``rollout``'s dict of (steps, trials, ...) arrays).
  """
  def act(state, control):
    plan_state, plan_key = control
    key = jax.random.fold_in(plan_key, state.info["task"].t)
    obs, force, target = state.obs[:6], state.obs[6:9], state.obs[9:12]
    # what the arm holds now: a K_prev model's first rollout step (a VIC holds no K: any will do)
    last = task_env.robot.previous_stiffness(state.pipeline_state, plan_state.mean[0])
    stiffness, plan_state, info = planner.plan(model_state, plan_state, obs, force, target,
                                               cost_params, key, last)
    return stiffness, (plan_state, plan_key), info.nonfinite_costs

  states, (plan_states, _), out = rollout(task_env, act, carry.state,
                                          (carry.plan_state, carry.plan_key), steps)
  return MPVICCarry(states, plan_states, carry.plan_key), out


def run_mpvic(task_env: TaskEnv, planner: mpc.MPVICPlanner, model_state, cost_params,
              trials: int, key: jax.Array,
              start_stiffness: float | None = None) -> dict[str, jax.Array]:
  """Deep MPVIC on ``trials`` whole episodes of a task: ``mpvic_start`` (from
  ``start_stiffness``) then one ``mpvic_steps`` over the episode. Returns its dict of (steps,
  trials, ...) arrays."""
  carry = mpvic_start(task_env, planner, trials, key, start_stiffness)
  return mpvic_steps(task_env, planner, model_state, cost_params, carry, task_env.config.steps)[1]


def run_policy(task_env: TaskEnv, policy, trials: int, key: jax.Array) -> dict[str, jax.Array]:
  """A policy ``policy(obs, key) -> action`` (action in [-1, 1]^3, ``TaskEnv.step``'s) on
  ``trials`` episodes, the same trials as ``run_mpvic(..., trials, key)`` (same reset keys).
  Returns ``rollout``'s dict of (steps, trials, ...) arrays (``nonfinite_costs`` is 0: no plan)."""
  require_positive_int("trials", trials)
  k_reset, k_act = jax.random.split(key)

  def act(state, act_key):
    action = policy(state.obs, jax.random.fold_in(act_key, state.info["task"].t))
    return task_env.action_to_stiffness(action), act_key, jnp.zeros((), jnp.int32)

  states = jax.vmap(task_env.reset)(jax.random.split(k_reset, trials))
  return rollout(task_env, act, states, jax.random.split(k_act, trials),
                 task_env.config.steps)[2]


def run_stiffness(task_env: TaskEnv, stiffness: jax.Array,
                  reset_keys: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The episodes of ``reset_keys`` (trials, 2) under the stiffness schedule ``stiffness``
  (steps, trials, 3) N/m. Returns (the trials' first observations (trials, 12), ``rollout``'s
  dict of (steps, trials, ...) arrays): ``transitions`` of the two are the episodes' model
  transitions."""
  def act(state, schedule):
    return schedule[state.info["task"].t], schedule, jnp.zeros((), jnp.int32)

  states = jax.vmap(task_env.reset)(reset_keys)
  out = rollout(task_env, act, states, jnp.swapaxes(stiffness, 0, 1), stiffness.shape[0])[2]
  return states.obs, out
