"""CEM optimiser: known minimisers of quadratics, bounds, non-finite costs, determinism, configs."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpvic_jax.planning import cem


def quadratic(optimum, scale=1.0):
  return lambda actions, key: jnp.sum(((actions - optimum) / scale) ** 2, axis=(1, 2))


def small_config(lower, upper, **kw):
  return cem.CEMConfig(**{**dict(population=100, elites=10, alpha=0.1, iterations=25, horizon=2,
                                 lower=tuple(lower), upper=tuple(upper)), **kw})


@pytest.mark.parametrize("jit", [True, False])
def test_reaches_minimiser_of_quadratic_including_clipped_one(jit):
  # PETS's initial std (width / 4) puts a bound 2 sigma from the middle, where CEM's shrinking
  # variance often stalls short of it; width / 2 reaches it reliably.
  config = small_config((0.0, -5.0, 100.0), (3000.0, 5.0, 200.0), population=200, elites=40,
                        iterations=20, initial_std=(1500.0, 5.0, 50.0))
  optimum = jnp.array([[700.0, 9.0, 150.0], [2500.0, -1.0, 50.0]])  # 9 and 50: outside bounds
  expected = jnp.clip(optimum, jnp.array(config.lower), jnp.array(config.upper))
  width = np.array(config.upper) - np.array(config.lower)
  run = lambda key: cem.optimise(config, cem.init(config), quadratic(optimum, width), key)
  if jit:
    state, info = jax.jit(run)(jax.random.PRNGKey(0))
  else:
    with jax.disable_jit():
      state, info = run(jax.random.PRNGKey(0))
  error = np.abs(np.asarray(state.mean) - expected) / width
  assert np.all(error < 0.03), error
  assert int(info.nonfinite_costs) == 0 and np.isfinite(float(info.best_cost))


# float32-representable, normal (XLA's CPU flushes subnormals to zero) bounds
f32 = lambda lo, hi: st.floats(lo, hi, width=32, allow_subnormal=False)
bound_pairs = st.tuples(f32(-1e4, 1e4), f32(0.0, 5e3)).map(
    lambda p: (p[0], float(np.float32(p[0] + p[1]))))


@given(bounds=st.lists(bound_pairs, min_size=3, max_size=3),
       mean=st.lists(st.floats(-3e4, 3e4), min_size=3, max_size=3),
       std=st.lists(st.floats(0.0, 1e4), min_size=3, max_size=3),
       handling=st.sampled_from(cem.BOUND_HANDLING), seed=st.integers(0, 2 ** 31 - 1))
def test_samples_stay_within_any_bounds(bounds, mean, std, handling, seed):
  lower, upper = zip(*bounds)
  config = cem.CEMConfig(population=64, elites=8, horizon=3, lower=lower, upper=upper,
                         bound_handling=handling)
  state = cem.CEMState(jnp.broadcast_to(jnp.array(mean), (3, 3)),
                       jnp.broadcast_to(jnp.array(std), (3, 3)))
  samples = np.asarray(cem.sample(config, state, jax.random.PRNGKey(seed)))  # eager: no compile
  assert np.all(np.isfinite(samples))
  assert np.all(samples >= np.float32(lower)) and np.all(samples <= np.float32(upper))


@pytest.mark.parametrize("handling", cem.BOUND_HANDLING)
@pytest.mark.parametrize("lower, upper, start", [
    ((0.0, 0.0, 1.0), (0.0, 10.0, 1.0), (0.0, 50.0, 0.0)),  # degenerate axes, mean outside
    ((-1e4, 5.0, 0.0), (-9e3, 6.0, 3000.0), (0.0, 5.5, 3000.0)),
])
def test_refined_mean_stays_within_bounds(lower, upper, start, handling):
  config = cem.CEMConfig(population=32, elites=4, iterations=3, horizon=2, lower=lower,
                         upper=upper, bound_handling=handling)
  state = cem.CEMState(jnp.broadcast_to(jnp.array(start), (2, 3)), cem.init(config).std)
  refined, _ = cem.optimise(config, state, lambda a, _: jnp.sum(a ** 2, (1, 2)),
                            jax.random.PRNGKey(0))
  assert np.all(np.asarray(refined.mean) >= np.float32(lower))
  assert np.all(np.asarray(refined.mean) <= np.float32(upper))


def test_nonfinite_costs_rank_last_and_are_counted():
  config = small_config((0.0,) * 3, (3000.0,) * 3)

  def cost(actions, key):  # diverges (NaN / inf) for K_x above 1000, else prefers K_x high
    c = -actions[:, 0, 0] + jnp.sum(actions[:, :, 1:], axis=(1, 2)) * 0
    c = jnp.where(actions[:, 0, 0] > 1000.0, jnp.nan, c)
    return jnp.where(actions[:, 1, 0] > 2000.0, jnp.inf, c)

  plan = jax.jit(lambda k: cem.optimise(config, cem.init(config), cost, k))
  state, info = plan(jax.random.PRNGKey(1))
  assert int(info.nonfinite_costs) > 0
  assert np.all(np.isfinite(np.asarray(state.mean)))
  assert 900.0 < float(state.mean[0, 0]) <= 1000.0  # best finite is just below the cliff
  assert float(info.best_actions[0, 0]) <= 1000.0 and float(info.best_actions[1, 0]) <= 2000.0


@given(values=st.lists(st.sampled_from([0.0, 1.0, 2.5, -3.0, math.inf]) | f32(-10.0, 10.0),
                       min_size=1, max_size=40), data=st.data())
def test_select_picks_the_cheapest_ties_to_the_lower_index(values, data):
  """Both selections (ranks up to RANK_SELECTION_MAX_POPULATION, lax.top_k above) against
  numpy's stable argsort: exactly ``elites`` chosen, the cheapest, equal costs by index; the best
  is numpy's argmin (the first of equal lowest costs)."""
  costs = np.asarray(values, np.float32)
  elites = data.draw(st.integers(1, len(costs)))
  expected = np.zeros(len(costs), bool)
  expected[np.argsort(costs, kind="stable")[:elites]] = True
  best = np.arange(len(costs)) == np.argmin(costs)
  is_elite, is_best = cem.select(jnp.asarray(costs), elites)
  np.testing.assert_array_equal(np.asarray(is_elite), expected)
  np.testing.assert_array_equal(np.asarray(is_best), best)
  padded = np.concatenate([costs, np.full(cem.RANK_SELECTION_MAX_POPULATION, np.inf, np.float32)])
  is_elite, is_best = cem.select(jnp.asarray(padded), elites)  # above the threshold: top_k
  np.testing.assert_array_equal(np.asarray(is_elite)[:len(costs)], expected)  # padding after all
  np.testing.assert_array_equal(np.asarray(is_best)[:len(costs)], best)


def test_select_counts_signed_zeros_equal_on_both_paths():
  """-0.0 and +0.0 tie (numpy's order, the ranks'), so the lower index wins on the top_k path
  too, whose sort alone puts -0.0 first (hypothesis found [0.0, -0.0])."""
  costs = np.asarray([0.0, -0.0, 1.0], np.float32)
  padded = np.concatenate([costs, np.full(cem.RANK_SELECTION_MAX_POPULATION, np.inf, np.float32)])
  for values in (costs, padded):
    is_elite, is_best = cem.select(jnp.asarray(values), 1)
    np.testing.assert_array_equal(np.asarray(is_elite)[:3], [True, False, False])
    np.testing.assert_array_equal(np.asarray(is_best)[:3], [True, False, False])


def test_update_matches_numpy_on_the_sampled_sequences():
  """Each iteration's refit (elites, smoothed mean and variance, best sequence, best and elite
  costs) against float64 numpy on the very sequences the optimiser sampled (recorded, not
  jitted)."""
  config = cem.CEMConfig(population=50, elites=7, alpha=0.3, iterations=3, horizon=2,
                         lower=(0.0, -1.0, 5.0), upper=(100.0, 1.0, 6.0), fixed=(None, None, 5.5))
  cost = lambda a: np.sum(np.sin(np.asarray(a, np.float64) / 7.0), axis=(1, 2))
  seen = []
  with jax.disable_jit():
    state, info = cem.optimise(config, cem.init(config),
                               lambda a, key: seen.append(np.asarray(a)) or jnp.asarray(cost(a)),
                               jax.random.PRNGKey(0))
  start = cem.init(config)
  mean, var = np.asarray(start.mean, np.float64), np.asarray(start.std, np.float64) ** 2
  best, best_actions = np.inf, None
  for actions in seen:
    costs = cost(actions)
    if costs.min() < best:
      best_actions = actions[np.argmin(costs)]
    elites = actions[np.argsort(costs, kind="stable")[:config.elites]].astype(np.float64)
    mean = np.clip(config.alpha * mean + (1 - config.alpha) * elites.mean(0), config.lower,
                   config.upper)
    var = config.alpha * var + (1 - config.alpha) * elites.var(0)
    best = min(best, costs.min())
  mean[:, 2], var[:, 2] = 5.5, 0.0
  np.testing.assert_allclose(np.asarray(state.mean), mean, rtol=1e-5, atol=1e-4)
  np.testing.assert_allclose(np.asarray(state.std), np.sqrt(var), rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(float(info.best_cost), best, rtol=1e-5)
  np.testing.assert_array_equal(np.asarray(info.best_actions), best_actions)  # the very sequence
  np.testing.assert_allclose(float(info.elite_cost), np.sort(cost(seen[-1]))[:config.elites].mean(),
                             rtol=1e-5)


def test_cost_inputs_reach_the_cost_one_slice_per_iteration_and_are_checked():
  """``cost_inputs`` (leading axis = iterations) hands iteration i its slice i, in order; a
  wrong leading size is a clear error before tracing."""
  config = cem.CEMConfig(population=8, elites=2, iterations=3, horizon=1)
  seen = []
  cost = lambda a, inputs: seen.append(jax.tree.map(np.asarray, inputs)) or jnp.sum(a, axis=(1, 2))
  with jax.disable_jit():
    cem.optimise(config, cem.init(config), cost, jax.random.PRNGKey(0),
                 {"step": jnp.arange(3.0), "pair": jnp.ones((3, 2))})
  assert [float(x["step"]) for x in seen] == [0.0, 1.0, 2.0]
  assert all(x["pair"].shape == (2,) for x in seen)
  for bad in (jnp.arange(4.0), {"ok": jnp.arange(3.0), "short": jnp.arange(2.0)}, jnp.float32(1)):
    with pytest.raises(ValueError, match="cost_inputs.*iterations=3"):
      cem.optimise(config, cem.init(config), cost, jax.random.PRNGKey(0), bad)


def test_same_key_same_result_and_fixed_axes_held():
  config = small_config((0.0,) * 3, (3000.0,) * 3, fixed=(None, None, 1000.0))
  cost = quadratic(jnp.full((2, 3), 400.0))
  run = jax.jit(lambda k: cem.optimise(config, cem.init(config), cost, k))
  a, b, c = run(jax.random.PRNGKey(3)), run(jax.random.PRNGKey(3)), run(jax.random.PRNGKey(4))
  np.testing.assert_array_equal(a[0].mean, b[0].mean)
  assert not np.array_equal(a[0].mean, c[0].mean)
  np.testing.assert_array_equal(a[0].mean[:, 2], 1000.0)
  samples = cem.sample(config, cem.init(config), jax.random.PRNGKey(0))
  np.testing.assert_array_equal(samples[..., 2], 1000.0)


def test_truncate_sampler_matches_the_truncated_normal_closed_form():
  """The inverse-CDF sampler (``sample_from_uniform``) against the moments of a standard normal
  truncated to [a, b]: mean (phi(a) - phi(b)) / Z, variance 1 + (a phi(a) - b phi(b)) / Z -
  mean^2, Z = Phi(b) - Phi(a); windows [-2, 2] (mean inside the bounds), [0, 2] and [-2, 0]
  (mean on the lower / upper bound)."""
  phi = lambda x: math.exp(-x * x / 2) / math.sqrt(2 * math.pi)
  cdf = lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2)))

  def moments(a, b):
    z = cdf(b) - cdf(a)
    mean = (phi(a) - phi(b)) / z
    return mean, math.sqrt(1 + (a * phi(a) - b * phi(b)) / z - mean ** 2)

  config = cem.CEMConfig(population=40_000, elites=8, horizon=1, lower=(0.0,) * 3,
                         upper=(3000.0,) * 3)
  mean, std = np.array([1500.0, 0.0, 3000.0]), 300.0
  state = cem.CEMState(jnp.asarray(mean[None], jnp.float32), jnp.full((1, 3), std))
  units = (np.asarray(cem.sample(config, state, jax.random.PRNGKey(0)))[:, 0] - mean) / std
  for axis, (a, b) in enumerate([(-2.0, 2.0), (0.0, 2.0), (-2.0, 0.0)]):
    expected_mean, expected_std = moments(a, b)
    assert abs(np.mean(units[:, axis]) - expected_mean) < 0.015
    assert abs(np.std(units[:, axis]) - expected_std) < 0.015
    assert a <= units[:, axis].min() and units[:, axis].max() <= b


def test_erfinv_against_a_float64_reference():
  """``cem.erfinv`` on a grid of float32 x in (-1, 1) (dense up to 1 - 6e-8, where the tail
  polynomial holds) against erf's float64 inverse by Newton's method on ``math.erf``: relative
  error below 1e-6 everywhere (XLA's own ``jax.scipy.special.erfinv`` reaches 5.8e-6 there)."""
  x = np.concatenate([np.linspace(-0.99999994, 0.99999994, 200_001, dtype=np.float32),
                      np.float32(1) - np.logspace(-7.2, -1, 2_000).astype(np.float32)])
  x = x[np.abs(x) < 1]
  got = np.asarray(jax.jit(cem.erfinv)(x), np.float64)
  erf = np.vectorize(math.erf)
  z = got.copy()
  for _ in range(3):  # Newton on erf(z) = x in float64 from the float32 answer
    z -= (erf(z) - x.astype(np.float64)) / (2 / math.sqrt(math.pi) * np.exp(-z * z))
  assert np.all(np.isfinite(got))
  assert np.max(np.abs(got - z) / np.maximum(np.abs(z), 1e-30)) < 1e-6


def test_standard_normal_moments_quantiles_and_jax_agreement():
  """200 000 draws: mean 0, variance 1, the 1%/50%/99% quantiles of N(0, 1) (-2.3263, 0, 2.3263),
  the same draws for the same key, and within float rounding of ``jax.random.normal`` (same
  uniforms, same transform)."""
  key = jax.random.PRNGKey(7)
  draws = np.asarray(cem.standard_normal(key, (200_000,)))
  assert abs(draws.mean()) < 0.01 and abs(draws.std() - 1) < 0.01
  np.testing.assert_allclose(np.quantile(draws, [0.01, 0.5, 0.99]), [-2.3263, 0.0, 2.3263],
                             atol=0.03)
  np.testing.assert_array_equal(draws, np.asarray(cem.standard_normal(key, (200_000,))))
  np.testing.assert_allclose(draws, np.asarray(jax.random.normal(key, (200_000,))), atol=1e-4)


def test_cap_sampler_collapses_at_a_bound_truncate_does_not():
  """Why 'truncate' is CEMConfig's default: PETS's cap leaves no spread once the mean sits on
  K_min."""
  at_bound = lambda config: cem.CEMState(jnp.zeros((2, 3)), cem.init(config).std)
  cap = small_config((0.0,) * 3, (3000.0,) * 3, bound_handling="cap")
  trunc = small_config((0.0,) * 3, (3000.0,) * 3)
  assert float(jnp.max(cem.sample(cap, at_bound(cap), jax.random.PRNGKey(0)))) == 0.0
  spread = cem.sample(trunc, at_bound(trunc), jax.random.PRNGKey(0))
  assert float(jnp.min(spread)) >= 0.0 and float(jnp.mean(spread)) > 100.0


def test_warm_started_plans_settle_near_a_bound_the_cost_always_prefers():
  """The ceiling task c's stiffness is judged against (docs/journal/tasks.md): with a cost that
  always
  prefers more K on x and y, warm-started simulation-preset plans (shift between plans, PETS's
  initial std) put the first step's K within a few percent of the upper bound, never above it
  ('truncate' keeps its window inside the bounds, so its mean settles ~3% short; 'cap' closer)."""
  for handling, floor in (("truncate", 0.95), ("cap", 0.99)):
    config = cem.CEMConfig(bound_handling=handling)
    cost = lambda actions, key: -jnp.sum(actions[..., :2], axis=(1, 2))
    plan = jax.jit(lambda state, key: cem.optimise(config, state, cost, key)[0])
    state, firsts = cem.init(config), []
    for key in jax.random.split(jax.random.PRNGKey(0), 30):
      state = plan(state, key)
      firsts.append(np.asarray(state.mean[0, :2]))
      state = cem.shift(config, state)
    settled = np.asarray(firsts[10:]) / config.upper[0]
    assert np.all(settled <= 1.0) and settled.mean() > floor, (handling, settled.mean())


def test_shift_warm_start():
  config = small_config((0.0,) * 3, (3000.0,) * 3, horizon=3)
  state = cem.CEMState(jnp.arange(9.0).reshape(3, 3), jnp.ones((3, 3)))
  shifted = cem.shift(config, state)
  np.testing.assert_array_equal(shifted.mean[:2], state.mean[1:])
  np.testing.assert_array_equal(shifted.mean[2], 1500.0)
  np.testing.assert_array_equal(shifted.std, 750.0)
  # 'last': the new last step is the plan's own last step again (a compliant plan stays so).
  last = cem.shift(dataclasses.replace(config, shift_fill="last"), state)
  np.testing.assert_array_equal(last.mean[:2], state.mean[1:])
  np.testing.assert_array_equal(last.mean[2], state.mean[2])
  np.testing.assert_array_equal(last.std, 750.0)


@pytest.mark.parametrize("overrides, match", [
    (dict(elites=300), "elites=300 must be <= population=200"),
    (dict(horizon=0), "horizon"), (dict(iterations=-1), "iterations"),
    (dict(lower=(0.0, 10.0, 0.0), upper=(1.0, 5.0, 1.0)), r"lower\[1\]=10.0 must be <= upper\[1\]"),
    (dict(upper=(float("inf"), 1.0, 1.0)), "must be finite"),
    (dict(shift_fill="first"), "shift_fill='first' must be one of"),
    (dict(lower=(float("nan"), 0.0, 0.0)), "must be finite"),
    (dict(alpha=1.0), "alpha"), (dict(fixed=(None, 5000.0, None)), r"fixed\[1\]"),
    (dict(fixed=(None,)), "one entry"), (dict(bound_handling="clip"), "bound_handling"),
    (dict(initial_std=(1.0, 0.0, 1.0)), "initial_std"),
])
def test_bad_config_rejected(overrides, match):
  with pytest.raises(ValueError, match=match):
    cem.CEMConfig(**overrides)


def test_init_at_a_given_action_clipped_with_held_axes_kept():
  config = cem.CEMConfig(population=8, elites=2, iterations=1, horizon=4, lower=(0.0,) * 3,
                         upper=(3000.0,) * 3, fixed=(None, None, 1000.0))
  middle, given = cem.init(config), cem.init(config, jnp.array([300.0, 5000.0, 50.0]))
  np.testing.assert_array_equal(middle.mean, np.broadcast_to([1500.0, 1500.0, 1000.0], (4, 3)))
  np.testing.assert_array_equal(given.mean, np.broadcast_to([300.0, 3000.0, 1000.0], (4, 3)))
  np.testing.assert_array_equal(given.std, middle.std)
