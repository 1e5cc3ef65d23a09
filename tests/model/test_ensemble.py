"""The PE model against a system with known dynamics and known noise.

The known system is the ideal impedance (``analytic.ideal_impedance_step``, itself checked against
a fine numerical integration below) with Gaussian noise of known standard deviation added to the
next state. One small ensemble is fitted once per module.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpvic_jax.model import analytic, fused_mlp, layers
from mpvic_jax.model.analytic import ideal_impedance_step
from mpvic_jax.model.dataset import Dataset, dataset_from_transitions, model_inputs
from mpvic_jax.model.ensemble import (
  EnsembleConfig,
  ProbabilisticEnsemble,
  epistemic_variance,
  total_variance,
)
from mpvic_jax.planning import mpc

NOISE_STD = np.array([1e-2] * 3 + [1e-1] * 3, np.float32)  # m, m/s


STIFFNESS_RANGE = (100.0, 400.0)  # N/m: a range a small model fits in seconds


def sample_inputs(seed, n, scale=1.0):
  """Random (obs, K, force, target); ``scale`` > 1 leaves the training distribution."""
  return analytic.random_inputs(jax.random.PRNGKey(seed), n, STIFFNESS_RANGE, scale)


def noisy_dataset(seed, n):
  transitions = analytic.noisy_transitions(jax.random.PRNGKey(seed), n, NOISE_STD, STIFFNESS_RANGE)
  return dataset_from_transitions(*transitions)


def test_analytic_step_matches_numerical_integration():
  obs, _, force, target = sample_inputs(3, 8)
  stiffness = np.array([0.0, 1e-4, 1.0, 50.0, 400.0, 1000.0, 3000.0, 2.0], np.float32)[:, None]
  stiffness = np.repeat(stiffness, 3, 1)
  obs, force, target = (np.asarray(a, np.float64) for a in (obs, force, target))
  x, v = obs[:, :3], obs[:, 3:]
  dt, steps = 0.1, 20000
  h = dt / steps
  for _ in range(steps):  # semi-implicit Euler, M = 1, D = 2 sqrt(K)
    v = v + h * (-stiffness * (x - target) - 2 * np.sqrt(stiffness) * v + force)
    x = x + h * v
  expected = np.concatenate([x, v], 1)
  got = np.asarray(ideal_impedance_step(obs, stiffness, force, target, dt=dt))
  np.testing.assert_allclose(got, expected, atol=2e-4, rtol=2e-3)


@pytest.fixture(scope="module")
def fitted():
  config = EnsembleConfig(num_members=3, hidden_sizes=(64, 64), batch_size=256, max_epochs=60)
  ensemble = ProbabilisticEnsemble(config)
  data = noisy_dataset(0, 16000)
  state, summary = ensemble.fit(ensemble.init(jax.random.PRNGKey(0)), data, jax.random.PRNGKey(1))
  return ensemble, state, summary


def test_fit_recovers_mean_dynamics_and_noise_variance(fitted):
  ensemble, state, summary = fitted
  assert summary["epochs"] >= 5 and summary["skipped_minibatches"] == 0
  obs, stiffness, force, target = sample_inputs(5, 4000)
  true_delta = np.asarray(ideal_impedance_step(obs, stiffness, force, target)) - obs
  mean, var = ensemble.predict(state, model_inputs(obs, stiffness, force, target))
  assert mean.shape == var.shape == (3, 4000, 6)
  rms_error = np.sqrt(np.mean((np.asarray(mean).mean(0) - true_delta) ** 2, axis=0))
  assert np.all(rms_error < 0.35 * NOISE_STD), rms_error / NOISE_STD
  variance_ratio = np.asarray(var).mean(axis=(0, 1)) / NOISE_STD ** 2
  assert np.all(np.abs(variance_ratio - 1.0) < 0.2), variance_ratio


def test_epistemic_variance_small_inside_and_large_outside(fitted):
  ensemble, state, _ = fitted
  inside = model_inputs(*sample_inputs(6, 2000))
  outside = model_inputs(*sample_inputs(6, 2000, scale=4.0))
  epi_in = np.asarray(epistemic_variance(ensemble.predict(state, inside)[0])).mean(0)
  epi_out = np.asarray(epistemic_variance(ensemble.predict(state, outside)[0])).mean(0)
  assert np.all(epi_in < 0.25 * NOISE_STD ** 2), epi_in / NOISE_STD ** 2
  assert np.all(epi_out > 10.0 * epi_in), epi_out / epi_in


def test_predict_per_member_matches_shared_input(fitted):
  ensemble, state, _ = fitted
  x = model_inputs(*sample_inputs(7, 10)).reshape(2, 5, 15)
  mean, var = ensemble.predict(state, x)
  assert mean.shape == (3, 2, 5, 6)
  stacked = jnp.broadcast_to(x.reshape(1, 10, 15), (3, 10, 15))
  mean_pm, var_pm = ensemble.predict(state, stacked, per_member=True)
  np.testing.assert_allclose(mean_pm, mean.reshape(3, 10, 6), rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(var_pm, var.reshape(3, 10, 6), rtol=1e-6, atol=1e-10)
  with pytest.raises(ValueError, match="input_dim=15"):
    ensemble.predict(state, jnp.zeros((4, 14)))
  with pytest.raises(ValueError, match="num_members=3"):
    ensemble.predict(state, jnp.zeros((2, 4, 15)), per_member=True)


def test_for_inference_predicts_the_same_from_fewer_buffers(fitted):
  ensemble, state, _ = fitted
  light = state.for_inference()
  x = model_inputs(*sample_inputs(8, 50))
  for a, b in zip(ensemble.predict(state, x), ensemble.predict(light, x)):
    np.testing.assert_array_equal(a, b)
  # what goes: exactly the optimiser's leaves (Adam: a count and two moments per parameter)
  dropped = len(jax.tree.leaves(state)) - len(jax.tree.leaves(light))
  params = len(jax.tree.leaves(state.params))
  assert dropped == len(jax.tree.leaves(state.opt_state)) == 1 + 2 * params


def test_bf16_prediction_matches_float32_within_bfloat16_rounding(fitted):
  """'bf16' keeps hidden activations in bfloat16 (8-bit mantissa): its predictions must stay
  within a few bf16 roundings of full precision's, far inside the data's noise."""
  ensemble, state, _ = fitted
  x = model_inputs(*sample_inputs(8, 2000))
  bf16 = ProbabilisticEnsemble(dataclasses.replace(ensemble.config, matmul_precision="bf16"))
  (mean, var), (mean16, var16) = ensemble.predict(state, x), bf16.predict(state, x)
  assert mean16.dtype == var16.dtype == jnp.float32
  error = np.abs(np.asarray(mean16) - np.asarray(mean))
  rms = np.sqrt(np.mean(error ** 2, axis=(0, 1)))
  assert np.all(rms < 0.05 * NOISE_STD), rms / NOISE_STD  # measured ~0.02
  assert np.all(error.max(axis=(0, 1)) < 0.25 * NOISE_STD), error.max(axis=(0, 1)) / NOISE_STD
  assert np.all(rms > 1e-4 * NOISE_STD), "bf16 predicted float32's values: not running in bf16"
  np.testing.assert_allclose(var16, var, rtol=0.1)


def test_the_accelerator_layout_builds_on_the_cpu_with_the_same_predictions(fitted):
  """``platform='gpu'`` builds the accelerator's layer structure (one matmul for both output
  heads, split after; bf16 hidden activations) on any backend: a CPU test of the GPU program's
  numbers. At 'highest' it predicts what the CPU layout predicts; at 'bf16' its hidden layers
  hand bfloat16 on, where the CPU layout keeps float32, within bf16 rounding."""
  ensemble, state, _ = fitted
  x = model_inputs(*sample_inputs(8, 200))
  gpu = ProbabilisticEnsemble(dataclasses.replace(ensemble.config, platform="gpu"))
  for a, b in zip(ensemble.predict(state, x), gpu.predict(state, x)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
  lowered = jax.jit(gpu.predict).lower(state, x).as_text()
  cpu_lowered = jax.jit(ensemble.predict).lower(state, x).as_text()
  assert lowered.count("dot_general") < cpu_lowered.count("dot_general")  # heads in one matmul
  bf16 = {p: ProbabilisticEnsemble(dataclasses.replace(ensemble.config, matmul_precision="bf16",
                                                       platform=p)) for p in ("cpu", "gpu")}
  gpu_text = jax.jit(bf16["gpu"].predict).lower(state, x).as_text()
  assert "bf16" in gpu_text.split("dot_general", 2)[1][:400]  # a hidden layer's bf16 output
  (m_cpu, _), (m_gpu, _) = bf16["cpu"].predict(state, x), bf16["gpu"].predict(state, x)
  error = np.abs(np.asarray(m_gpu) - np.asarray(m_cpu)).max(axis=(0, 1))
  assert np.all(error < 0.25 * NOISE_STD), error / NOISE_STD


def _float64_forward(params, xn):
  """The raw last-layer output of EnsembleMLP in float64 numpy (an independent forward pass)."""
  h = np.asarray(xn, np.float64)
  layers = fused_mlp.layers_of(params)
  for i, (kernel, bias) in enumerate(layers):
    h = np.einsum("bni,bio->bno", h, np.asarray(kernel, np.float64)) + np.asarray(bias)[:, None]
    if i < len(layers) - 1:
      h = h / (1.0 + np.exp(-h))
  return h


def test_fused_kernel_matches_a_float64_forward_pass(fitted):
  """fused_mlp.forward (Pallas's interpreter here, the same kernel a GPU compiles) against a
  float64 forward pass: bf16 rounding error only, no more than XLA's bf16 path has; 100 rows is
  not a multiple of the block, so the padded tail is exercised; a shared (1, n, in) input gives
  what its copy for every member gives."""
  ensemble, state, _ = fitted
  xn = jax.random.normal(jax.random.PRNGKey(5), (ensemble.num_members, 100, 15))
  raw = np.asarray(fused_mlp.forward(state.params, xn))
  exact = _float64_forward(state.params, xn)
  assert raw.shape == exact.shape == (ensemble.num_members, 100, 12)
  bf16 = ProbabilisticEnsemble(dataclasses.replace(ensemble.config, matmul_precision="bf16"))
  xla_mean = np.asarray(bf16.network.apply(state.params, xn)[0])  # the raw output's first half
  fused_error = np.sqrt(np.mean((raw[..., :6] - exact[..., :6]) ** 2))
  xla_error = np.sqrt(np.mean((xla_mean - exact[..., :6]) ** 2))
  scale = np.sqrt(np.mean(exact[..., :6] ** 2))
  assert 1e-5 * scale < fused_error < 0.01 * scale, fused_error / scale  # bf16, not float32
  assert fused_error < 1.5 * xla_error, (fused_error, xla_error)
  np.testing.assert_allclose(raw[..., 6:], exact[..., 6:], atol=0.02 * np.abs(exact[..., 6:]).max())
  shared = fused_mlp.forward(state.params, xn[:1])
  np.testing.assert_array_equal(np.asarray(shared), np.asarray(fused_mlp.forward(
      state.params, jnp.broadcast_to(xn[:1], xn.shape))))


def test_fused_predict_under_vmap_matches_the_xla_path(fitted, monkeypatch):
  """'bf16-fused' predict with the kernel switched on (as on a GPU; interpreted here) folds a
  vmapped robot axis into its rows: the numbers of predicting robot by robot, and within
  bf16 rounding of the XLA bf16 path, for shared and per-member (TS-inf) inputs."""
  ensemble, state, _ = fitted
  monkeypatch.setattr(fused_mlp, "available", lambda: True)
  fused = ProbabilisticEnsemble(dataclasses.replace(ensemble.config, matmul_precision="bf16-fused"))
  xla = ProbabilisticEnsemble(dataclasses.replace(ensemble.config, matmul_precision="bf16"))
  assert fused.fused and not xla.fused
  b = ensemble.num_members
  obs, stiffness, force, target = sample_inputs(9, 3 * b * 40)
  x = model_inputs(obs, stiffness, force, target)
  for per_member, batch in ((False, x.reshape(3, b * 40, 15)), (True, x.reshape(3, b, 40, 15))):
    mapped = jax.jit(jax.vmap(lambda xi: fused.predict(state, xi, per_member=per_member)))(batch)
    single = jax.jit(lambda xi: fused.predict(state, xi, per_member=per_member))
    one_by_one = [single(xi) for xi in batch]
    reference = jax.vmap(lambda xi: xla.predict(state, xi, per_member=per_member))(batch)
    for i in range(2):  # mean, var
      np.testing.assert_allclose(np.asarray(mapped[i]),  # up to XLA's float32 rounding
                                 np.stack([np.asarray(o[i]) for o in one_by_one]), rtol=1e-5,
                                 atol=1e-7)
    error = np.abs(np.asarray(mapped[0]) - np.asarray(reference[0]))
    assert np.all(np.sqrt(np.mean(error ** 2, axis=(0, 1, 2))) < 0.05 * NOISE_STD)
    np.testing.assert_allclose(mapped[1], reference[1], rtol=0.1)


def _float64_rollout(state, obs, stiffness, force, target, noise):
  """TS-inf in float64 numpy: member b's particles obs[b] through H steps of its Gaussian."""
  nz = jax.tree.map(lambda a: np.asarray(a, np.float64), state.normaliser)
  p = state.params["params"]
  max_lv, min_lv = (np.asarray(p[k], np.float64)[:, None] for k in ("max_logvar", "min_logvar"))
  softplus = lambda a: np.logaddexp(a, 0.0)
  s, out = np.asarray(obs, np.float64), []
  for h in range(noise.shape[0]):
    x = np.concatenate([s, stiffness[h], force[h], target[h]], -1)
    raw = _float64_forward(state.params, (x - nz.input_mean) / nz.input_std)
    logvar = max_lv - softplus(max_lv - raw[..., 6:])
    logvar = min_lv + softplus(logvar - min_lv)
    s = (s + raw[..., :6] * nz.target_std + nz.target_mean
         + np.sqrt(np.exp(logvar)) * nz.target_std * noise[h])
    out.append(s)
  return np.stack(out)


def test_fused_rollout_matches_a_float64_rollout(fitted, monkeypatch):
  """fused_mlp.rollout (the whole TS-inf horizon in one kernel; interpreted here) against a
  float64 rollout: bf16 error only, no more than the XLA bf16 path's step-by-step rollout; 45
  particles (not a multiple of the block) over 3 steps (padded to 4); under vmap the numbers of
  rolling out robot by robot."""
  ensemble, state, _ = fitted
  monkeypatch.setattr(fused_mlp, "available", lambda: True)
  b, n, h = ensemble.num_members, 45, 3
  obs, stiffness, force, target = sample_inputs(10, h * b * n)
  obs = np.asarray(obs[:b * n]).reshape(b, n, 6)
  stiffness, force, target = (np.asarray(a).reshape(h, b, n, 3) for a in (stiffness, force, target))
  noise = np.asarray(jax.random.normal(jax.random.PRNGKey(11), (h, b, n, 6)))
  exact = _float64_rollout(state, obs, stiffness, force, target, noise)
  planners = {precision: mpc.MPVICPlanner(ProbabilisticEnsemble(dataclasses.replace(
      ensemble.config, matmul_precision=precision)), mpc.tracking_cost,
      mpc.PlannerConfig(particles=ensemble.num_members)) for precision in ("bf16", "bf16-fused")}
  assert planners["bf16-fused"].model.fused
  args = (obs, stiffness, force, target, noise)
  got = {k: np.asarray(jax.jit(p.rollout_ts_inf)(state, *args)) for k, p in planners.items()}
  assert got["bf16-fused"].shape == exact.shape == (h, b, n, 6)
  error = {k: np.sqrt(np.mean((v - exact) ** 2)) for k, v in got.items()}
  scale = np.sqrt(np.mean((exact - obs) ** 2))  # the motion over the horizon
  assert 1e-5 * scale < error["bf16-fused"] < 0.01 * scale, error["bf16-fused"] / scale
  assert error["bf16-fused"] < 1.5 * error["bf16"], error
  robots = [tuple(np.roll(a, i, axis=-2) for a in args) for i in range(3)]  # 3 robots' inputs
  batched = tuple(np.stack(a) for a in zip(*robots))
  rollout = planners["bf16-fused"].rollout_ts_inf
  mapped = np.asarray(jax.jit(jax.vmap(rollout, in_axes=(None, 0, 0, 0, 0, 0)))(state, *batched))
  # Up to rounding: XLA's CPU dots may sum a batched matmul in another order than a single one,
  # and a float32 difference that flips one bf16 rounding moves a value by ~1e-5 of itself; a
  # robot mixed up with another would be off by the motion itself (scale).
  for i, robot in enumerate(robots):
    np.testing.assert_allclose(mapped[i], np.asarray(jax.jit(rollout)(state, *robot)),
                               rtol=1e-4, atol=1e-4 * scale)


def test_fused_precision_trains_through_the_xla_path(monkeypatch):
  """The kernel has no gradient: with 'bf16-fused' (kernel switched on, as on a GPU) an epoch
  trains through the 'bf16' XLA path and gives 'bf16''s parameters exactly."""
  monkeypatch.setattr(fused_mlp, "available", lambda: True)
  config = EnsembleConfig(num_members=2, hidden_sizes=(16,), batch_size=64)
  data = noisy_dataset(4, 512)
  results = []
  for precision in ("bf16", "bf16-fused"):
    ensemble = ProbabilisticEnsemble(dataclasses.replace(config, matmul_precision=precision))
    state = ensemble.init(jax.random.PRNGKey(0))
    bootstrap = ensemble.bootstrap_indices(jax.random.PRNGKey(1), 512)
    state, _ = jax.jit(ensemble.train_epoch)(state, data, bootstrap, jax.random.PRNGKey(2))
    results.append(jax.tree.leaves(state.params))
  for a, b in zip(*results):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_fused_precision_needs_power_of_two_widths():
  EnsembleConfig(matmul_precision="bf16-fused", hidden_sizes=(16, 256))
  for widths in ((100,), (512,), (8,)):
    with pytest.raises(ValueError, match=r"hidden_sizes=.*power of two in \[16, 256\]"):
      EnsembleConfig(matmul_precision="bf16-fused", hidden_sizes=widths)
  with pytest.raises(ValueError, match=r"input_dim=300: the fused kernel takes at most 256"):
    fused_mlp.check_hidden_sizes((16,), input_dim=300)
  with pytest.raises(ValueError, match=r"input_dim=16 must be 15 .* or 18 \(and K_prev"):
    EnsembleConfig(input_dim=16)
  with pytest.raises(ValueError, match=r"output width \(2 x output_dim\)=260"):
    EnsembleConfig(matmul_precision="bf16-fused", output_dim=130)


def test_variance_formulas_against_direct_computation():
  rng = np.random.default_rng(8)
  means = rng.normal(size=(5, 7, 6))
  variances = rng.uniform(0.1, 2.0, size=(5, 7, 6))
  mean_bar = means.mean(0)
  np.testing.assert_allclose(epistemic_variance(jnp.asarray(means)),
                             ((means - mean_bar) ** 2).sum(0) / 4, rtol=1e-5)
  # Total variance = variance of samples of the equal-weight mixture (Monte Carlo).
  member = rng.integers(0, 5, size=200000)
  samples = means[member, 0, 0] + np.sqrt(variances[member, 0, 0]) * rng.standard_normal(200000)
  total = np.asarray(total_variance(jnp.asarray(means), jnp.asarray(variances)))[0, 0]
  assert abs(samples.var() - total) < 0.02 * total


@pytest.fixture(scope="module")
def tiny():
  config = EnsembleConfig(num_members=2, hidden_sizes=(16, 16), batch_size=64, max_epochs=3)
  return ProbabilisticEnsemble(config), noisy_dataset(1, 1000)


def test_same_seed_gives_bitwise_same_parameters(tiny):
  ensemble, data = tiny
  runs = [ensemble.fit(ensemble.init(jax.random.PRNGKey(4)), data, jax.random.PRNGKey(k))[0]
          for k in (9, 9, 10)]
  leaves = [jax.tree.leaves(r.params) for r in runs]
  assert all(np.array_equal(a, b) for a, b in zip(leaves[0], leaves[1]))
  assert not all(np.array_equal(a, b) for a, b in zip(leaves[0], leaves[2]))


def test_padding_never_changes_the_split_bootstrap_or_shuffle(tiny):
  ensemble, data = tiny[0], tiny[1]
  n, rows, key = 600, 1000, jax.random.PRNGKey(3)
  exact = jax.tree.map(lambda a: a[:n], data)
  padded = jax.tree.map(lambda a: jnp.zeros_like(a).at[:n].set(a[:n]), data)  # rows 600+ zero
  n_hold = ensemble.config.holdout_size(n)
  train, hold = ensemble.split_holdout(exact, key)
  train_p, hold_p = ensemble.split_holdout(padded, key, jnp.int32(n), jnp.int32(n_hold))
  assert len(train.inputs) == n - n_hold and len(hold.inputs) == n_hold
  np.testing.assert_array_equal(train_p.inputs[:n - n_hold], train.inputs)
  np.testing.assert_array_equal(hold_p.inputs[:n_hold], hold.inputs)
  # every row of the first n exactly once, in train or holdout
  used = np.concatenate([np.asarray(train.inputs), np.asarray(hold.inputs)])
  assert sorted(map(tuple, used)) == sorted(map(tuple, np.asarray(exact.inputs)))
  boot = ensemble.bootstrap_indices(key, n - n_hold)
  boot_p = ensemble.bootstrap_indices(key, jnp.int32(n - n_hold), rows)
  np.testing.assert_array_equal(boot_p[:, :n - n_hold], boot)
  assert int(boot.max()) < n - n_hold and int(boot.min()) >= 0
  batches = ensemble.epoch_batches(boot, key)
  batches_p = ensemble.epoch_batches(boot_p, key, jnp.int32(n - n_hold))
  np.testing.assert_array_equal(batches_p[:len(batches)], batches)
  for member in range(ensemble.num_members):  # a shuffle: the same multiset per member
    steps = len(batches) * ensemble.config.batch_size
    order = np.sort(np.asarray(batches[:, member]).ravel())
    assert np.all(np.isin(order, np.asarray(boot[member])))
    assert len(order) == steps


def test_fits_padded_to_a_capacity_compile_once_and_match_unpadded_fits(tiny):
  config, data = tiny[0].config, tiny[1]
  subsets = [jax.tree.map(lambda a, n=n: a[:n], data) for n in (600, 1000)]
  padded, exact = ProbabilisticEnsemble(config), ProbabilisticEnsemble(config)
  for subset in subsets:
    start = padded.init(jax.random.PRNGKey(4))
    a, summary_a = padded.fit(start, subset, jax.random.PRNGKey(9), capacity=1000)
    b, summary_b = exact.fit(start, subset, jax.random.PRNGKey(9))
    # The same split, resamples and minibatches; only float sums over padded arrays (normaliser,
    # holdout means) are ordered differently, a rounding-level difference.
    assert summary_a["epochs"] == summary_b["epochs"]
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-5)
  for program in ("_jit_prepare_fit", "_jit_fit_epoch"):  # one of each for both sizes
    assert getattr(padded, program)._cache_size() == 1
    assert getattr(exact, program)._cache_size() == 2
  with pytest.raises(ValueError, match="capacity=500"):
    padded.fit(padded.init(jax.random.PRNGKey(4)), data, jax.random.PRNGKey(9), capacity=500)


def test_nonfinite_minibatches_are_skipped_and_counted(tiny):
  ensemble, data = tiny
  state = ensemble.init(jax.random.PRNGKey(0))
  bootstrap = ensemble.bootstrap_indices(jax.random.PRNGKey(1), 1000)
  steps = 1000 // 64
  all_bad = Dataset(data.inputs, jnp.full_like(data.targets, jnp.nan))
  new, metrics = ensemble.train_epoch(state, all_bad, bootstrap, jax.random.PRNGKey(2))
  assert int(metrics["skipped"]) == steps and int(new.skipped_steps) == steps
  assert int(new.steps) == 0
  for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(state.params)):
    np.testing.assert_array_equal(a, b)
  one_bad = Dataset(data.inputs.at[17, 3].set(jnp.inf), data.targets)
  new, metrics = ensemble.train_epoch(state, one_bad, bootstrap, jax.random.PRNGKey(2))
  occurrences = int(np.sum(np.asarray(bootstrap) == 17))
  assert 1 <= int(metrics["skipped"]) <= max(occurrences, 1) and int(new.steps) > 0
  assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(new.params))


@pytest.mark.parametrize("field, value, match", [
    ("num_members", 0, "num_members"), ("num_members", 1, "num_members"),
    ("hidden_sizes", (64, 0), "hidden_sizes"), ("hidden_sizes", (), "hidden_sizes"),
    ("batch_size", -3, "batch_size"), ("learning_rate", float("nan"), "learning_rate"),
    ("holdout_fraction", 0.0, "holdout_fraction"), ("matmul_precision", "fp8", "matmul_precision"),
])
def test_bad_config_rejected(field, value, match):
  with pytest.raises(ValueError, match=match):
    EnsembleConfig(**{field: value})


def test_bad_data_rejected_before_compile():
  ensemble = ProbabilisticEnsemble(EnsembleConfig(num_members=2, hidden_sizes=(8,), batch_size=64))
  state = ensemble.init(jax.random.PRNGKey(0))
  good = noisy_dataset(2, 200)
  key = jax.random.PRNGKey(0)
  cases = [
      (Dataset(good.inputs[:, :14], good.targets), r"inputs has shape \(200, 14\)"),
      (Dataset(good.inputs[:0], good.targets[:0]), "empty"),
      (Dataset(good.inputs.at[5, 2].set(jnp.nan), good.targets), "non-finite"),
      (Dataset(good.inputs, good.targets.at[7, 0].set(jnp.inf)), "targets has 1 row"),
      (Dataset(good.inputs[:60], good.targets[:60]), "batch_size=64 is larger"),
  ]
  for data, match in cases:
    with pytest.raises(ValueError, match=match):
      ensemble.fit(state, data, key)
  with pytest.raises(ValueError, match="opt_state is None"):
    ensemble.fit(state.for_inference(), good, key)
  for program in ("_jit_prepare_fit", "_jit_fit_epoch"):  # nothing compiled
    assert getattr(ensemble, program)._cache_size() == 0


def test_silu_and_softplus_match_their_closed_forms():
  """``layers.silu`` (tanh form) and ``layers.softplus`` (log form, for XLA's CPU code)
  against float64 x·sigmoid(x) and log(1 + e^x), values and gradients (sigmoid(x) for
  softplus), from -100 to 100: within float32 rounding; absolutely, silu within 2e-6 (the tanh
  form's tail near x = -16, where 1 + tanh(x/2) is below float32's spacing at 1: the spacing of
  float32 at |x| = 16) and softplus within 6e-8 where it is tiny."""
  x = np.concatenate([np.linspace(-100.0, 100.0, 4001), [-17.0, -1e-3, 0.0, 1e-3, 17.0]])
  sigmoid = 1.0 / (1.0 + np.exp(-x))
  silu, softplus = x * sigmoid, np.logaddexp(x, 0.0)
  xs = jnp.asarray(x, jnp.float32)
  np.testing.assert_allclose(np.asarray(layers.silu(xs)), silu, rtol=2e-6, atol=2e-6)
  np.testing.assert_allclose(np.asarray(layers.softplus(xs)), softplus, rtol=2e-6, atol=6e-8)
  grad = jax.vmap(jax.grad(layers.softplus))(xs)
  np.testing.assert_allclose(np.asarray(grad), sigmoid, rtol=1e-5, atol=1e-7)
  d_silu = jax.vmap(jax.grad(layers.silu))(xs)
  np.testing.assert_allclose(np.asarray(d_silu), sigmoid * (1 + x * (1 - sigmoid)), rtol=1e-5,
                             atol=2e-6)
