"""Deep MPVIC planner with the known ideal-impedance model as model and plant.

Expectations (paper, Fig. 6 and eq. (7)): stiffness rises with the external force and with the
deviation from the target, falls with α_R (which then lets the arm deviate more), and stays near
K_min at rest. The tracking cost's own optimum under a constant force F is K* = (9e8 F² / α_R)^¼
(``TrackingCostParams`` doc), which the closed loop must approach.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpvic_jax.model import analytic, fused_mlp
from mpvic_jax.model.dataset import Normaliser, dataset_from_transitions
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.planning import cem, mpc

T = 20
K_MAX = 3000.0


@pytest.fixture(scope="module")
def planner():
  return mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                          mpc.PlannerConfig(particles=5))


def closed_loop(planner, plant_step, obs, forces, targets, cost_params, key):
  """The planner against a plant ``plant_step(obs, stiffness, force, target) -> next_obs`` for T
  steps (one ``lax.scan``; obs (6,), forces and targets (T, 3), the planner seeing the current
  one). Returns dict of (T, ...) arrays: obs (state at each step), stiffness, nonfinite_costs."""
  def step(carry, inputs):
    obs, plan_state = carry
    force, target, k = inputs
    stiffness, plan_state, info = planner.plan(None, plan_state, obs, force, target, cost_params, k)
    return (plant_step(obs, stiffness, force, target), plan_state), {
        "obs": obs, "stiffness": stiffness, "nonfinite_costs": info.nonfinite_costs}

  keys = jax.random.split(key, forces.shape[0])
  return jax.lax.scan(step, (obs, planner.init()), (forces, targets, keys))[1]


@pytest.fixture(scope="module")
def closed_loops(planner):
  """Closed loops for (force along x, alpha_r, initial x offset): one compile for all."""
  cases = [(0.0, 0.1, 0.0), (2.0, 0.1, 0.0), (10.0, 0.1, 0.0), (10.0, 0.01, 0.0),
           (0.0, 0.1, 0.05)]
  forces = jnp.array([[[f, 0.0, 0.0]] * T for f, _, _ in cases])
  obs = jnp.array([[x0, 0, 0, 0, 0, 0] for _, _, x0 in cases], jnp.float32)
  alpha_r = jnp.array([a for _, a, _ in cases])

  def one(obs, forces, alpha_r):
    params = mpc.TrackingCostParams(alpha_r=alpha_r)
    return closed_loop(planner, analytic.ideal_impedance_step, obs, forces,
                               jnp.zeros((T, 3)), params, jax.random.PRNGKey(0))

  out = jax.jit(jax.vmap(one))(obs, forces, alpha_r)
  return {case: jax.tree.map(lambda a, i=i: np.asarray(a[i]), out) for i, case in enumerate(cases)}


def settled(run, field):
  return run[field][-5:].mean(axis=0)


def test_compliant_at_rest(closed_loops):
  k_rest = settled(closed_loops[(0.0, 0.1, 0.0)], "stiffness")
  assert np.all(k_rest < 0.1 * K_MAX), k_rest


def test_capped_sampler_settles_closer_to_k_min_at_rest_and_still_reacts(closed_loops):
  """At exact rest only the α_R term costs, so K's optimum is the bound K_min = 0. PETS's 'cap'
  sampler shrinks σ with the distance to the bound and so approaches it further than the
  default 'truncate' (whose σ restarts at (upper - lower) / 4 every plan); under a 10 N force it
  still rises to the cost optimum's neighbourhood."""
  capped = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                            mpc.PlannerConfig(cem=cem.CEMConfig.simulation(bound_handling="cap"),
                                              particles=5))
  force = jnp.zeros((T, 3)).at[T // 2:, 0].set(10.0)
  run = jax.jit(lambda key: closed_loop(capped, analytic.ideal_impedance_step, jnp.zeros(6),
                                               force, jnp.zeros((T, 3)),
                                               mpc.TrackingCostParams(), key))(
      jax.random.PRNGKey(0))
  k = np.asarray(run["stiffness"])
  k_rest_cap = k[T // 2 - 3:T // 2].mean()
  k_rest_truncate = closed_loops[(0.0, 0.1, 0.0)]["stiffness"][T // 2 - 3:T // 2].mean()
  assert 0.0 <= k_rest_cap < 0.5 * k_rest_truncate, (k_rest_cap, k_rest_truncate)
  assert k[-3:, 0].mean() > 0.5 * (9e8 * 10.0 ** 2 / 0.1) ** 0.25, k[-3:, 0]  # K* = 970 N/m


def test_first_plan_starts_from_the_stiffness_acting_now():
  """``init(stiffness)``: the robot preset's first plan at rest (only α_R costs, optimum K_min)
  moves from where the arm's stiffness is, not from the middle of the bounds: five iterations
  at momentum 0.5 leave it between its start and the optimum."""
  robot = mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                           mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), propagation="mean"))
  plan = jax.jit(robot.plan)
  first = {}
  for start in (None, 300.0, 3000.0):
    state = robot.init(None if start is None else jnp.full(3, start))
    k, _, _ = plan(None, state, jnp.zeros(6), jnp.zeros(3), jnp.zeros(3),
                   mpc.TrackingCostParams(), jax.random.PRNGKey(0))
    first[start] = np.asarray(k)
  assert np.all(first[300.0] < 0.5 * K_MAX) and np.all(first[300.0] < first[None]), first
  assert np.all(first[None] < first[3000.0]) and np.all(first[None] < 0.5 * K_MAX), first


def test_stiffness_rises_with_force_and_matches_cost_optimum(closed_loops):
  k = {f: settled(closed_loops[(f, 0.1, 0.0)], "stiffness")[0] for f in (0.0, 2.0, 10.0)}
  assert k[0.0] < k[2.0] < k[10.0], k
  optimum = (9e8 * 10.0 ** 2 / 0.1) ** 0.25  # 974 N/m
  assert abs(k[10.0] - optimum) < 0.2 * optimum, k[10.0]
  # the unloaded axes stay compliant
  assert np.all(settled(closed_loops[(10.0, 0.1, 0.0)], "stiffness")[1:] < 0.1 * K_MAX)


def test_larger_alpha_r_gives_lower_stiffness_and_larger_deviation(closed_loops):
  compliant, stiff = closed_loops[(10.0, 0.1, 0.0)], closed_loops[(10.0, 0.01, 0.0)]
  assert settled(compliant, "stiffness")[0] < 0.8 * settled(stiff, "stiffness")[0]
  assert settled(compliant, "obs")[0] > 1.2 * settled(stiff, "obs")[0] > 0.0
  # the plant's own static deflection F/K confirms the deviation the planner accepted
  k = settled(compliant, "stiffness")[0]
  assert abs(settled(compliant, "obs")[0] - 10.0 / k) < 0.2 * 10.0 / k


def test_deviation_from_target_raises_stiffness(closed_loops):
  displaced = closed_loops[(0.0, 0.1, 0.05)]["stiffness"][0, 0]
  at_rest = closed_loops[(0.0, 0.1, 0.0)]["stiffness"][0, 0]
  assert displaced > at_rest + 200.0, (displaced, at_rest)
  assert abs(closed_loops[(0.0, 0.1, 0.05)]["obs"][-1, 0]) < 0.01  # and it returns to the target


def test_ts_inf_particles_and_mean_propagation_agree_on_a_deterministic_model():
  """Particle bookkeeping vs a second implementation: with zero model noise and identical
  members, every particle of a sequence follows the same path, so TS-inf (balanced P = 10, dealt
  in turn P = 1 and P = 3) and mean propagation give identical sequence costs."""
  model = analytic.IdealImpedanceModel(num_members=5)
  actions = cem.sample(cem.CEMConfig(), cem.init(cem.CEMConfig()), jax.random.PRNGKey(0))
  args = (None, jnp.array([0.02, -0.01, 0.0, 0.1, 0.0, -0.1]), jnp.array([5.0, -3.0, 1.0]),
          jnp.array([0.0, 0.05, 0.0]), mpc.TrackingCostParams(), actions, jax.random.PRNGKey(1))
  costs = {}
  for propagation, particles in (("mean", 1), ("ts_inf", 10), ("ts_inf", 1), ("ts_inf", 3)):
    planner = mpc.MPVICPlanner(model, mpc.tracking_cost,
                               mpc.PlannerConfig(particles=particles, propagation=propagation))
    costs[(propagation, particles)] = np.asarray(jax.jit(planner.sequence_costs)(*args))
  np.testing.assert_allclose(costs[("ts_inf", 10)], costs[("mean", 1)], rtol=1e-5)
  np.testing.assert_allclose(costs[("ts_inf", 1)], costs[("mean", 1)], rtol=1e-5)
  np.testing.assert_allclose(costs[("ts_inf", 3)], costs[("mean", 1)], rtol=1e-5)


def test_ts_inf_noise_given_or_drawn_from_the_key_agree():
  """``sequence_costs`` with ``noise`` (what ``plan`` passes, drawn for all iterations at once)
  against the same draw made from ``key`` inside; neither is an error before tracing."""
  model = analytic.IdealImpedanceModel(num_members=5, noise_std=0.01)
  planner = mpc.MPVICPlanner(model, mpc.tracking_cost, mpc.PlannerConfig(particles=10))
  actions = cem.sample(cem.CEMConfig(), cem.init(cem.CEMConfig()), jax.random.PRNGKey(0))
  args = (None, jnp.zeros(6), jnp.array([5.0, -3.0, 1.0]), jnp.zeros(3),
          mpc.TrackingCostParams(), actions)
  key = jax.random.PRNGKey(1)
  drawn = planner.sequence_costs(*args, key)
  given = planner.sequence_costs(*args, noise=cem.standard_normal(key, planner.noise_shape()))
  np.testing.assert_array_equal(np.asarray(given), np.asarray(drawn))
  other = planner.sequence_costs(*args, jax.random.PRNGKey(2))
  assert not np.allclose(np.asarray(other), np.asarray(drawn))  # the noise matters here
  with pytest.raises(ValueError, match="needs a key or the noise"):
    planner.sequence_costs(*args)
  fewer = planner.sequence_costs(*args[:-1], actions[:50], key)  # not the CEM's population
  assert fewer.shape == (50,) and np.all(np.isfinite(np.asarray(fewer)))


class NaNAboveModel(analytic.IdealImpedanceModel):
  """The ideal model, but its prediction is NaN whenever K_x > 1500 N/m (a 'diverged' model)."""

  def predict(self, params, x, per_member=False):
    mean, var = super().predict(params, x, per_member)
    bad = (x[..., 6] > 1500.0)[..., None]
    bad = bad if per_member else jnp.broadcast_to(bad, mean.shape[:-1] + (1,))
    return jnp.where(bad, jnp.nan, mean), var


def test_nan_model_never_yields_nan_stiffness():
  planner = mpc.MPVICPlanner(NaNAboveModel(num_members=5), mpc.tracking_cost, mpc.PlannerConfig())
  state = planner.init()
  stiffness, state, info = jax.jit(planner.plan)(None, state, jnp.zeros(6), jnp.array([20.0, 0, 0]),
                                                 jnp.zeros(3), mpc.TrackingCostParams(alpha_r=0.01),
                                                 jax.random.PRNGKey(0))
  assert np.all(np.isfinite(np.asarray(stiffness))) and np.all(np.isfinite(np.asarray(state.mean)))
  assert int(info.nonfinite_costs) > 0
  assert float(stiffness[0]) <= 1500.0  # it wants more, but only finite candidates count


def test_same_key_same_plan_and_batch_equals_single(planner):
  obs = jnp.array([[0.0] * 6, [0.03, 0, 0, 0, 0, 0], [0.0, 0, 0.01, 0, 0.1, 0]])
  force = jnp.array([[0.0, 0, 0], [5.0, 0, 0], [0, 0, -10.0]])
  states = jax.tree.map(lambda a: jnp.stack([a] * 3), planner.init())
  params = mpc.TrackingCostParams()
  key = jax.random.PRNGKey(7)
  batch = jax.jit(planner.plan_batch)
  k1, _, _ = batch(None, states, obs, force, jnp.zeros((3, 3)), params, key)
  k2, _, _ = batch(None, states, obs, force, jnp.zeros((3, 3)), params, key)
  np.testing.assert_array_equal(k1, k2)
  keys = jax.random.split(key, 3)
  single = jax.jit(planner.plan)
  for i in range(3):
    ki, _, _ = single(None, planner.init(), obs[i], force[i], jnp.zeros(3), params, keys[i])
    np.testing.assert_allclose(ki, k1[i], rtol=1e-4, atol=1e-2)


class DisagreeingModel(analytic.IdealImpedanceModel):
  """Members agree at K_x = 0 and disagree more the higher K_x (epistemic grows with K_x)."""

  def spread(self, k_x):
    return k_x

  def predict(self, params, x, per_member=False):
    mean, var = super().predict(params, x, per_member)
    offsets = (jnp.arange(self.num_members) - 2.0).reshape((-1,) + (1,) * (mean.ndim - 1))
    return mean + offsets * 1e-5 * self.spread(x[..., 6:7]), var


@pytest.mark.parametrize("apply", ["mean", "best"])
def test_exploration_cost_seeks_epistemic_variance(apply):
  planner = mpc.MPVICPlanner(DisagreeingModel(num_members=5), mpc.exploration_cost,
                             mpc.PlannerConfig(propagation="mean", apply=apply))
  stiffness, _, info = jax.jit(planner.plan)(None, planner.init(), jnp.zeros(6), jnp.zeros(3),
                                             jnp.zeros(3), mpc.ExplorationCostParams(),
                                             jax.random.PRNGKey(0))
  assert float(stiffness[0]) > 0.8 * K_MAX and float(info.best_cost) < 0.0


class DisagreeingAtLowStiffness(DisagreeingModel):
  """Members disagree more the lower K_x: curiosity wants a compliant x axis."""

  def spread(self, k_x):
    return K_MAX - k_x


def test_position_bound_keeps_predicted_positions_inside():
  """20 N along x from rest: the compliant K_x that curiosity seeks lets the ideal impedance
  travel more than 5 cm in the first 0.1 s step (up to 0.5 F/M t² = 10 cm at K = 0). With a 5 cm
  bound the plan must stiffen x until the closed-form next position is within it."""
  planner = mpc.MPVICPlanner(DisagreeingAtLowStiffness(num_members=5), mpc.exploration_cost,
                             mpc.PlannerConfig(propagation="mean", apply="best"))
  plan = jax.jit(planner.plan)
  force, bound = jnp.array([20.0, 0.0, 0.0]), 0.05

  def first_step_x(position_bound):
    params = mpc.ExplorationCostParams(position_bound=position_bound)
    k, _, info = plan(None, planner.init(), jnp.zeros(6), force, jnp.zeros(3), params,
                      jax.random.PRNGKey(0))
    x1 = analytic.ideal_impedance_step(jnp.zeros(6), k, force, jnp.zeros(3))[0]
    return float(k[0]), float(x1), int(info.nonfinite_costs)

  k_free, x_free, bad_free = first_step_x(jnp.inf)
  k_bounded, x_bounded, bad_bounded = first_step_x(bound)
  assert bad_free == bad_bounded == 0
  assert k_free < 0.2 * K_MAX and x_free > bound  # the paper's cost: compliant, leaves the box
  assert x_bounded <= bound * 1.05 and k_bounded > 2.0 * k_free


def test_exploration_planner_with_a_real_ensemble_runs_batched():
  ensemble = ProbabilisticEnsemble(EnsembleConfig(num_members=3, hidden_sizes=(16,)))
  config = mpc.PlannerConfig(cem=cem.CEMConfig.real_robot(), propagation="mean")
  planner = mpc.MPVICPlanner(ensemble, mpc.exploration_cost, config)
  n = 4
  states = jax.tree.map(lambda a: jnp.stack([a] * n), planner.init())
  stiffness, states, info = jax.jit(planner.plan_batch)(
      ensemble.init(jax.random.PRNGKey(0)), states, jnp.zeros((n, 6)), jnp.zeros((n, 3)),
      jnp.zeros((n, 3)), mpc.ExplorationCostParams(), jax.random.PRNGKey(1))
  assert stiffness.shape == (n, 3) and states.mean.shape == (n, 5, 3)
  assert np.all((np.asarray(stiffness) >= 0) & (np.asarray(stiffness) <= K_MAX))
  assert np.all(np.asarray(info.best_cost) < 0)


@pytest.mark.parametrize("propagation", ["mean", "ts_inf"])
def test_planner_through_the_fused_kernel_matches_the_xla_path(propagation, monkeypatch):
  """'bf16-fused' inside the batched planner (the kernel interpreted here, as compiled on a GPU:
  its batching rule under plan_batch's vmap, the CEM loops around it): sequence costs within
  bf16 rounding of the XLA bf16 planner's (on the CPU that path rounds as the kernel does, so
  they may agree exactly), and the same plans to within a few N/m."""
  monkeypatch.setattr(fused_mlp, "available", lambda: True)
  kernels = []  # names of the Pallas kernels traced: proof that the fused planner used them
  pallas_call = fused_mlp.pl.pallas_call
  monkeypatch.setattr(fused_mlp.pl, "pallas_call",
                      lambda *a, **kw: kernels.append(kw["name"]) or pallas_call(*a, **kw))
  jax.clear_caches()  # so that the kernels are traced here, not found in an earlier test's cache
  config = EnsembleConfig(num_members=3, hidden_sizes=(32, 32), matmul_precision="bf16")
  data = dataset_from_transitions(*analytic.noisy_transitions(jax.random.PRNGKey(1), 2000,
                                                               [1e-3] * 3 + [1e-2] * 3))
  state = ProbabilisticEnsemble(config).init(jax.random.PRNGKey(0)).replace(
      normaliser=Normaliser.from_data(data))  # physical-scale predictions, as a fitted model's
  cost, cost_params = ((mpc.exploration_cost, mpc.ExplorationCostParams()) if propagation == "mean"
                       else (mpc.tracking_cost, mpc.TrackingCostParams()))
  plan_config = mpc.PlannerConfig(cem=cem.CEMConfig(population=24, elites=6, iterations=2,
                                                     horizon=3), particles=3,
                                  propagation=propagation)
  planners = [mpc.MPVICPlanner(ProbabilisticEnsemble(dataclasses.replace(
      config, matmul_precision=precision)), cost, plan_config)
              for precision in ("bf16", "bf16-fused")]
  assert planners[1].model.fused and not planners[0].model.fused
  n = 3
  obs, _, force, target = analytic.random_inputs(jax.random.PRNGKey(2), n)
  actions = cem.sample(plan_config.cem, cem.init(plan_config.cem), jax.random.PRNGKey(3))
  costs, plans = [], []
  keys = [jax.random.PRNGKey(seed) for seed in (5, 6, 7, 8, 105)]
  for planner in planners:
    costs.append(np.asarray(jax.jit(planner.sequence_costs)(
        state, obs[0], force[0], target[0], cost_params, actions, jax.random.PRNGKey(4))))
    states = jax.tree.map(lambda a: jnp.stack([a] * n), planner.init())
    plan_batch = jax.jit(planner.plan_batch)
    plans.append(np.stack([plan_batch(state, states, obs, force, target, cost_params, key)[0]
                           for key in keys]))
  scale = np.max(np.abs(costs[0]))
  assert kernels and set(kernels) == {"ensemble_mlp_fused" if propagation == "mean"
                                      else "ensemble_rollout_fused"}
  assert np.max(np.abs(costs[1] - costs[0])) < 0.02 * scale
  # Same keys: the plans differ only where bf16 rounding flips an elite of this small population;
  # two keys differ by the sampling noise. The first well below the second.
  same_keys = np.mean(np.abs(plans[1][:4] - plans[0][:4]))
  other_keys = np.mean(np.abs(plans[0][1:] - plans[0][:4]))
  assert np.all(np.isfinite(plans[1])) and same_keys < 0.25 * other_keys


@pytest.mark.parametrize("make, match", [
    (lambda: mpc.PlannerConfig(particles=0), "particles"),
    (lambda: mpc.PlannerConfig(propagation="ts1"), "propagation"),
    (lambda: mpc.PlannerConfig(apply="first"), "apply"),
    (lambda: mpc.PlannerConfig(cem=cem.CEMConfig(lower=(0.0,), upper=(1.0,))), "3"),
    (lambda: mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.tracking_cost,
                              mpc.PlannerConfig(cem=cem.CEMConfig(population=201), particles=3)),
     "603 must be divisible by the model's 5 members"),
    (lambda: mpc.MPVICPlanner(analytic.IdealImpedanceModel(num_members=5), mpc.exploration_cost,
                              mpc.PlannerConfig()), "propagation='mean'"),
    (lambda: mpc.TrackingCostParams(work_scale=0.0),
     r"work_scale=0.0 must be .* > 0.0 \(N m\) or inf"),
    (lambda: mpc.TrackingCostParams(work_scale=float("-inf")), "work_scale=-inf must be"),
    (lambda: mpc.TrackingCostParams(alpha_r=-0.1), "alpha_r=-0.1 must be .* >= 0.0"),
    (lambda: mpc.TrackingCostParams(stiffness_scale=0), "stiffness_scale=0 must be .* > 0.0"),
    (lambda: mpc.TrackingCostParams(q_linear=float("nan")), "q_linear=nan"),
    (lambda: mpc.ExplorationCostParams(position_bound=-0.1), "position_bound=-0.1 must be"),
])
def test_bad_config_rejected(make, match):
  with pytest.raises(ValueError, match=match):
    make()


def test_cost_params_still_map_grad_and_vmap_as_pytrees():
  """The cost weights' checks look only at Python numbers: JAX's own rebuilds of the pytree
  (zeros from ``tree.map``, a gradient, a vmapped batch) are not weights and pass, and the
  gradient is the closed form: d/dα_R of α_R Σ R λ̃² = 3 (1500 / 3000)² at rest."""
  params = mpc.TrackingCostParams(work_scale=0.05)
  step = mpc.StepInfo(obs=jnp.zeros(6), next_obs=jnp.zeros(6), stiffness=jnp.full(3, 1500.0),
                      force=jnp.zeros(3), target=jnp.zeros(3), epistemic=None, step=jnp.int32(0))
  zeros = jax.tree.map(lambda a: a * 0, jax.device_put(params))
  assert float(zeros.work_scale) == 0.0
  grad = jax.grad(mpc.tracking_cost)(jax.device_put(params), step)
  np.testing.assert_allclose(float(grad.alpha_r), 3 * 0.25, rtol=1e-6)
  batch = jax.tree.map(lambda a: jnp.stack([a, a]), jax.device_put(params))
  batch = batch.replace(alpha_r=jnp.array([0.1, 0.2]))
  costs = jax.vmap(mpc.tracking_cost, in_axes=(0, None))(batch, step)
  np.testing.assert_allclose(np.asarray(costs), [0.075, 0.15], rtol=1e-6)


def test_linear_state_weight_scales_the_state_cost_by_one_plus_q_times_deviation():
  """Eq. (7) with Q linear in ||δp|| (the paper's choice for reference tracking), by hand:
  δp = 3 cm on x at rest -> state cost 100 * 0.03² = 0.09, compliance 0.1 * 3 * (1500/3000)²."""
  step = mpc.StepInfo(obs=jnp.zeros(6), next_obs=jnp.array([0.03, 0, 0, 0, 0, 0.0]),
                      stiffness=jnp.full(3, 1500.0), force=jnp.zeros(3), target=jnp.zeros(3),
                      epistemic=None, step=jnp.int32(0))
  compliance = 0.1 * 3 * 0.5 ** 2
  for q in (0.0, 50.0):
    cost = float(mpc.tracking_cost(mpc.TrackingCostParams(q_linear=q), step))
    np.testing.assert_allclose(cost, (1 + q * 0.03) * 0.09 + compliance, rtol=1e-6)


def test_compliance_weight_fades_with_the_work_held_against_the_force():
  """Eq. (7) with R a function of the state, by hand: 2 cm behind the target on x against a
  -4 N force, 1 cm on y with none; work_scale w: R_x / (1 + (0.08 / w)²), R_y and R_z whole.
  work_scale inf is the constant-R cost exactly."""
  step = mpc.StepInfo(obs=jnp.array([-0.02, -0.01, 0, 0, 0, 0.0]), next_obs=jnp.zeros(6),
                      stiffness=jnp.array([3000.0, 1500.0, 600.0]),
                      force=jnp.array([-4.0, 0.0, 0.0]), target=jnp.zeros(3), epistemic=None,
                      step=jnp.int32(0))
  lam2 = np.array([1.0, 0.25, 0.04])
  assert float(mpc.tracking_cost(mpc.TrackingCostParams(work_scale=jnp.inf), step)) == float(
      mpc.tracking_cost(mpc.TrackingCostParams(), step))
  for w in (0.08, 0.01):
    cost = float(mpc.tracking_cost(mpc.TrackingCostParams(work_scale=w), step))
    np.testing.assert_allclose(cost, 0.1 * (lam2[0] / (1 + (0.08 / w) ** 2) + lam2[1] + lam2[2]),
                               rtol=1e-6)


class _PrevEcho:
  """A K_prev model (18 inputs) whose every member predicts Δx = 1e-3 K_prev_x, nothing else,
  with no variance: a rollout's summed Δx is then 1e-3 (last_x + the sequence's steps 0..H-2)."""
  num_members = 2
  takes_prev_stiffness = True

  def predict(self, params, x, per_member=False):
    assert x.shape[-1] == 18
    mean = jnp.zeros(x.shape[:-1] + (6,)).at[..., 0].set(1e-3 * x[..., 15])
    if not per_member:
      mean = jnp.broadcast_to(mean, (self.num_members, *mean.shape))
    return mean, jnp.zeros_like(mean)


@pytest.mark.parametrize("propagation", ["mean", "ts_inf"])
def test_a_k_prev_model_reads_the_sequences_previous_step_and_the_stiffness_acting_now(
    propagation):
  """Each rollout step's K_prev is the sequence's step before, the first the ``last_stiffness``
  given: the cost (summed Δx) is the closed form above, for both propagations."""
  config = mpc.PlannerConfig(cem=cem.CEMConfig(horizon=4, population=6, elites=2, iterations=1),
                             particles=2, propagation=propagation)
  planner = mpc.MPVICPlanner(_PrevEcho(), lambda params, step: step.next_obs[..., 0]
                             - step.obs[..., 0], config)
  actions = jax.random.uniform(jax.random.PRNGKey(0), (6, 4, 3), minval=100.0, maxval=3000.0)
  last = jnp.array([700.0, 10.0, 20.0])
  costs = planner.sequence_costs(None, jnp.zeros(6), jnp.zeros(3), jnp.zeros(3), None, actions,
                                 key=jax.random.PRNGKey(1), last_stiffness=last)
  expected = 1e-3 * (last[0] + jnp.sum(actions[:, :3, 0], axis=1))
  np.testing.assert_allclose(costs, expected, rtol=1e-5)
  with pytest.raises(ValueError, match="pass last_stiffness"):
    planner.plan(None, planner.init(), jnp.zeros(6), jnp.zeros(3), jnp.zeros(3), None,
                 jax.random.PRNGKey(2))
