"""Robots (exploration envs, evaluation trials) sharded over 4 (forced host) CPU devices, in one
process or in two processes of 2 devices each (jax.distributed, as on two hosts): the same run as
on one device, and device counts that do not fit rejected. Runs in subprocesses: the device
count is fixed when JAX starts."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from conftest import TINY_EXPLORE

from mpvic_jax import explore as explore_cli
from mpvic_jax import sharding
from mpvic_jax.jobs import evaluate


def forced_devices_env(device_count):
  return {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={device_count}"}


def with_devices(module, args, device_count=4):
  return subprocess.run([sys.executable, "-m", module, *args], env=forced_devices_env(device_count),
                        capture_output=True, text=True, timeout=600)


def script_on_devices(path, text, device_count=4):
  """Runs the Python script ``text`` (written to ``path``) on ``device_count`` forced CPU devices;
  returns the JSON of its last output line."""
  path.write_text(text)
  result = subprocess.run([sys.executable, str(path)], env=forced_devices_env(device_count),
                          capture_output=True, text=True, timeout=600)
  assert result.returncode == 0, result.stderr[-2000:]
  return json.loads(result.stdout.strip().splitlines()[-1])


def explore_with_devices(out, devices, *flags):
  return with_devices("mpvic_jax.explore", explore_args(out, devices, *flags))


def explore_args(out, devices, *flags):
  return [*TINY_EXPLORE, "--devices", devices, *flags, "--out", str(out)]


def run_side_by_side(module, runs, log_dir):
  """``python -m module args`` with environment ``env`` for every ``name: (args, env)`` of
  ``runs``, all at once (as hosts of one job, or as independent runs: much of a tiny run is
  single-threaded start-up and compilation, so two cores finish them sooner side by side);
  returns {name: exit code}, each process's output in ``log_dir / f"{name}.log"``."""
  procs = {}
  for name, (args, env) in runs.items():
    log = open(log_dir / f"{name}.log", "w")  # files, not pipes: no blocked writer
    procs[name] = (subprocess.Popen([sys.executable, "-m", module, *args], env=env, stdout=log,
                                    stderr=subprocess.STDOUT), log)
  codes = {}
  try:
    for name, (proc, _) in procs.items():
      codes[name] = proc.wait(timeout=600)
  finally:  # on a timeout, no run is left behind to hold the cores through later tests
    for proc, log in procs.values():
      if proc.poll() is None:
        proc.kill()
        proc.wait()
      log.close()
  return codes


def on_two_hosts(module, args, log_dir):
  """``python -m module args --distributed`` as 2 processes of 2 CPU devices each, joined
  through a coordinator on localhost; returns their exit codes (logs ``process{0,1}.log`` in
  ``log_dir``)."""
  with socket.socket() as probe:
    probe.bind(("localhost", 0))
    port = probe.getsockname()[1]
  runs = {f"process{index}": ([*args, "--distributed"], {
      **forced_devices_env(2), "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
      "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(index)}) for index in range(2)}
  return list(run_side_by_side(module, runs, log_dir).values())


EVAL_FAST = ["--task", "a", "--trials", "4", "--duration", "1", "--cem-preset", "real_robot"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  root = tmp_path_factory.mktemp("sharded")
  env = forced_devices_env(4)
  codes = run_side_by_side("mpvic_jax.explore", {
      "1": (explore_args(root / "1", "1"), env), "4": (explore_args(root / "4", "4"), env),
      "4dp": (explore_args(root / "4dp", "4", "--data-parallel-fit"), env)}, root)
  for name, code in codes.items():
    assert code == 0, (root / f"{name}.log").read_text()[-2000:]
  return root


@pytest.mark.parametrize("sharded", ["4", "4dp"])
def test_sharded_run_equals_one_device(runs, sharded):
  """Robots over 4 devices, the model fitted on each (4) or data-parallel (4dp)."""
  one, four = (np.load(runs / d / "transitions.npz") for d in ("1", sharded))
  assert one.files == four.files
  for name in one.files:  # same transitions, to float32 rounding compounded over the rollout
    np.testing.assert_allclose(four[name], one[name], rtol=1e-3, atol=1e-3)
  summaries = [json.loads((runs / d / "summary.json").read_text()) for d in ("1", sharded)]
  assert summaries[0]["transitions"] == summaries[1]["transitions"]
  np.testing.assert_allclose(summaries[1]["free_space_mse_pos"], summaries[0]["free_space_mse_pos"],
                             rtol=1e-2)
  run = json.loads((runs / sharded / "config.json").read_text())["run"]
  assert run == {"devices": 4, "data_parallel_fit": sharded == "4dp",
                 "planning_precision": "highest"}


DATA_PARALLEL_FIT = """
import json, jax, numpy as np
from mpvic_jax import sharding
from mpvic_jax.model.dataset import Dataset
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
devices = jax.devices()
config = EnsembleConfig(hidden_sizes=(16, 16), batch_size=8, max_epochs=3)
rng = np.random.default_rng(0)
data = Dataset(rng.normal(size=(200, 15)).astype(np.float32),
               rng.normal(size=(200, 6)).astype(np.float32))
out = {}
for name, batch_devices in (("replicated", None), ("data_parallel", devices)):
  ensemble = ProbabilisticEnsemble(config, batch_devices=batch_devices)
  state = sharding.replicate(ensemble.init(jax.random.PRNGKey(0)), devices)
  fitted, _ = ensemble.fit(state, data, jax.random.PRNGKey(1))
  bootstrap = sharding.replicate(ensemble.bootstrap_indices(jax.random.PRNGKey(2), 200), devices)
  hlo = jax.jit(ensemble.train_epoch).lower(
      state, sharding.replicate(data, devices), bootstrap,
      jax.random.PRNGKey(3)).compile().as_text()
  out[name] = {"params": [np.asarray(a).tolist() for a in jax.tree.leaves(fitted.params)],
               "all_reduce": "all-reduce" in hlo}
print(json.dumps(out))
"""


def test_data_parallel_fit_splits_minibatches_and_matches(tmp_path):
  """The data-parallel fit sums gradients across the 4 devices (an all-reduce in its program,
  none in the replicated one) and reaches the replicated fit's parameters to float rounding."""
  out = script_on_devices(tmp_path / "fit.py", DATA_PARALLEL_FIT)
  assert out["data_parallel"]["all_reduce"] and not out["replicated"]["all_reduce"]
  for dp, rep in zip(out["data_parallel"]["params"], out["replicated"]["params"]):
    np.testing.assert_allclose(dp, rep, rtol=1e-4, atol=1e-5)


PLAN_ON_DEVICES = """
import functools, json, jax, jax.numpy as jnp, numpy as np
from mpvic_jax import sharding
from mpvic_jax.model import analytic, fused_mlp
from mpvic_jax.planning import cem, mpc
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
fused_mlp.available = lambda: True  # 'bf16-fused' takes the kernels (interpreted on the CPU)
devices = jax.devices()
ensemble = ProbabilisticEnsemble(EnsembleConfig(num_members=3, hidden_sizes=(32, 32),
                                                matmul_precision="bf16-fused"))
model = ensemble.init(jax.random.PRNGKey(0))
n = 8
obs, _, force, target = analytic.random_inputs(jax.random.PRNGKey(1), n)
out = {}
for propagation, cost, cost_params in (("ts_inf", mpc.tracking_cost, mpc.TrackingCostParams()),
                                       ("mean", mpc.exploration_cost, mpc.ExplorationCostParams())):
  planner = mpc.MPVICPlanner(ensemble, cost, mpc.PlannerConfig(
      cem=cem.CEMConfig(population=12, elites=4, iterations=2, horizon=3), particles=3,
      propagation=propagation))
  states = jax.tree.map(lambda a: jnp.stack([a] * n), planner.init())
  args = (states, obs, force, target)
  plans = {}
  for name, on in (("one", None), ("four", devices)):
    placed = args if on is None else sharding.split_batch(args, devices)
    fn = jax.jit(functools.partial(planner.plan_batch, devices=on))
    k, _, info = fn(model, placed[0], *placed[1:], cost_params, jax.random.PRNGKey(2))
    plans[name] = {"k": np.asarray(k).tolist(), "cost": np.asarray(info.best_cost).tolist(),
                   "spread": len(k.sharding.device_set)}
  out[propagation] = plans
try:  # 6 robots do not split over 4 devices
  planner.plan_batch(model, jax.tree.map(lambda a: a[:6], states), obs[:6], force[:6], target[:6],
                     cost_params, jax.random.PRNGKey(2), devices=devices)
except ValueError as err:
  out["uneven"] = str(err)
print(json.dumps(out))
"""


def test_planner_mapped_over_devices_equals_one_device(tmp_path):
  """plan_batch(devices=4 CPU devices) with 'bf16-fused' (the kernels interpreted): each device
  plans its 2 of 8 robots (shard_map), the result stays split over the 4, and the stiffness and
  costs are one device's (the keys are split per robot first), for TS-inf and 'mean'; 6 robots
  over the 4 devices are refused with a clear error."""
  out = script_on_devices(tmp_path / "plan.py", PLAN_ON_DEVICES)
  assert out.pop("uneven") == "robots (obs.shape[0])=6 must be divisible by the 4 devices it is " \
      "sharded over"
  for propagation, plans in out.items():
    assert plans["one"]["spread"] == 1 and plans["four"]["spread"] == 4, propagation
    np.testing.assert_allclose(plans["four"]["k"], plans["one"]["k"], rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(plans["four"]["cost"], plans["one"]["cost"], rtol=1e-4)
    assert len({tuple(k) for k in plans["one"]["k"]}) == 8  # robots planned apart


PLAN_SPLIT_OVER_DEVICES = """
import collections, json, re, jax, jax.numpy as jnp, numpy as np
from mpvic_jax.model import analytic, fused_mlp
from mpvic_jax.planning import cem, mpc
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
devices = jax.devices()

def collectives(lowered):  # {kind: count} of the compiled program's cross-device instructions
  kinds = re.findall(r"= \\S+ (all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)"
                     r"(?:-start)?\\(", lowered.compile().as_text())
  return dict(collections.Counter(kinds))

ensemble = ProbabilisticEnsemble(EnsembleConfig(num_members=3, hidden_sizes=(32, 32)))
model = ensemble.init(jax.random.PRNGKey(0))
obs, _, force, target = analytic.random_inputs(jax.random.PRNGKey(1), 2)
out = {}
for name, population, particles, propagation, cost, cost_params in (
    ("ts_inf", 12, 3, "ts_inf", mpc.tracking_cost, mpc.TrackingCostParams()),
    ("ts_inf_dealt", 12, 1, "ts_inf", mpc.tracking_cost, mpc.TrackingCostParams()),
    ("mean", 12, 1, "mean", mpc.exploration_cost, mpc.ExplorationCostParams())):
  config = mpc.PlannerConfig(cem=cem.CEMConfig(population=population, elites=4, iterations=2,
                                               horizon=3), particles=particles,
                             propagation=propagation)
  out[name] = {}
  for label, on in (("one", None), ("split", devices)):
    planner = mpc.MPVICPlanner(ensemble, cost, config, particle_devices=on)
    args = (model, planner.init(), obs[0], force[0], target[0], cost_params, jax.random.PRNGKey(2))
    plan = jax.jit(planner.plan)
    k, _, info = plan(*args)
    states = jax.tree.map(lambda a: jnp.stack([a] * 2), planner.init())
    batch_args = (model, states, obs, force, target, cost_params, jax.random.PRNGKey(3))
    batch_plan = jax.jit(planner.plan_batch)
    k_batch, _, _ = batch_plan(*batch_args)
    out[name][label] = {"k": np.asarray(k).tolist(), "cost": float(info.best_cost),
                        "k_batch": np.asarray(k_batch).tolist(),
                        "collectives": [collectives(plan.lower(*args)),
                                        collectives(batch_plan.lower(*batch_args))]}
errors = []
small = mpc.PlannerConfig(cem=cem.CEMConfig(population=15, elites=4, iterations=2, horizon=3),
                          particles=1)  # 15 x 1 / 3 = 5 particles a member: not over 4 devices
fused_mlp.available = lambda: True
fused = ProbabilisticEnsemble(EnsembleConfig(num_members=3, hidden_sizes=(32, 32),
                                             matmul_precision="bf16-fused"))
for make in (lambda: mpc.MPVICPlanner(ensemble, mpc.tracking_cost, small, particle_devices=devices),
             lambda: mpc.MPVICPlanner(fused, mpc.tracking_cost, config, particle_devices=devices),
             lambda: mpc.MPVICPlanner(ensemble, mpc.tracking_cost, config, particle_devices=devices)
             .plan_batch(model, None, obs, force, target, None, None, devices=devices)):
  try:
    make()
  except ValueError as err:
    errors.append(str(err))
out["errors"] = errors
print(json.dumps(out))
"""


def test_start_cpu_devices_sets_the_count_unless_xla_flags_force_one(tmp_path):
  """start_cpu_devices(3) before JAX starts gives 3 CPU devices; 0 gives one per core this
  process may use; a device count forced in XLA_FLAGS (here 4) wins."""
  script = ("import json, os, sys, jax\nfrom mpvic_jax import sharding\n"
            "sharding.start_cpu_devices(int(sys.argv[1]))\n"
            "print(json.dumps([len(jax.devices()), len(os.sched_getaffinity(0))]))\n")
  (tmp_path / "count.py").write_text(script)
  plain = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  counts = {}
  for name, count, env in (("three", 3, plain), ("cores", 0, plain),
                           ("forced", 3, forced_devices_env(4))):
    result = subprocess.run([sys.executable, str(tmp_path / "count.py"), str(count)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    counts[name] = json.loads(result.stdout.strip().splitlines()[-1])
  assert counts["three"][0] == 3 and counts["forced"][0] == 4
  assert counts["cores"][0] == counts["cores"][1]
  with pytest.raises(ValueError, match=r"count=-1 must be an integer >= 0"):
    sharding.start_cpu_devices(-1)  # refused before JAX is touched (it has started here)


def test_plan_split_over_devices_equals_one_device(tmp_path):
  """MPVICPlanner(particle_devices=4 CPU devices): XLA partitions each plan's rollouts (the
  compiled plan gathers across devices; one device's has no collective), and the stiffness and
  best cost are one device's, for TS-inf with P/B particles of every member, with dealt
  particles (P = 1) and for 'mean', alone and under plan_batch's vmap; rows that do not split
  evenly, a 'bf16-fused' model and plan_batch(devices=...) are refused before any trace."""
  out = script_on_devices(tmp_path / "split.py", PLAN_SPLIT_OVER_DEVICES)
  assert out.pop("errors") == [
      "particles per member (population x particles / members)=5 must be divisible by the 4 "
      "devices it is sharded over",
      "particle_devices: a 'bf16-fused' model's rollout kernel cannot be partitioned; use "
      "another precision or plan_batch(devices=...)",
      "plan_batch(devices=...) maps whole plans over devices; this planner already splits each "
      "plan over its particle_devices"]
  for name, plans in out.items():
    # split: in each CEM iteration (a while loop's body) one gather, of the costs; no more (XLA
    # left to itself also partitions the elite ranking: ~7 collectives an iteration)
    assert plans["one"]["collectives"] == [{}, {}], name
    assert plans["split"]["collectives"] == [{"all-gather": 1}] * 2, name
    np.testing.assert_allclose(plans["split"]["k"], plans["one"]["k"], rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(plans["split"]["cost"], plans["one"]["cost"], rtol=1e-4)
    np.testing.assert_allclose(plans["split"]["k_batch"], plans["one"]["k_batch"], rtol=1e-4,
                               atol=1e-2)


def test_device_counts_that_do_not_fit_are_rejected(tmp_path, capsys):
  result = explore_with_devices(tmp_path / "three", "3")  # 4 robots over 3 devices
  assert result.returncode == 2 and "divisible" in result.stderr
  assert not (tmp_path / "three").exists()
  result = explore_with_devices(tmp_path / "dp", "4", "--data-parallel-fit", "--batch-size", "6")
  assert result.returncode == 2
  assert "batch_size=6 must be divisible by the 4 devices each minibatch is split over" in \
      result.stderr
  assert not (tmp_path / "dp").exists()
  # in this process JAX sees one CPU device
  assert explore_cli.main(TINY_EXPLORE + ["--devices", "2", "--out", str(tmp_path / "two")]) == 2
  assert "only 1" in capsys.readouterr().err
  assert explore_cli.main(TINY_EXPLORE + ["--devices", "none", "--out", str(tmp_path / "x")]) == 2
  assert "--devices" in capsys.readouterr().err


def test_sharded_evaluation_equals_one_device(runs, tmp_path):
  """Task a's 4 trials split over 4 devices: the same time series as on one (same process
  setup), and the summary says how many devices ran it."""
  results = {d: with_devices("mpvic_jax.evaluate", ["--model", str(runs / "1"), *EVAL_FAST,
                                                    "--devices", d, "--out", str(tmp_path / d)])
             for d in ("1", "all")}
  for result in results.values():
    assert result.returncode == 0, result.stderr[-2000:]
  for variant in ("a_high", "a_low"):
    one, four = (np.genfromtxt(tmp_path / d / f"{variant}.csv", delimiter=",", names=True)
                 for d in ("1", "all"))
    assert one.shape == four.shape == (4 * 10,)
    for name in one.dtype.names:
      np.testing.assert_allclose(four[name], one[name], rtol=1e-3, atol=1e-3, err_msg=name)
  summaries = [json.loads((tmp_path / d / "summary.json").read_text()) for d in ("1", "all")]
  assert [s["devices"] for s in summaries] == [1, 4]


def test_trial_counts_that_do_not_fit_are_rejected(runs, tmp_path):
  result = with_devices("mpvic_jax.evaluate", ["--model", str(runs / "1"), *EVAL_FAST,
                                               "--trials", "3", "--devices", "4",
                                               "--out", str(tmp_path / "e")])
  assert result.returncode == 2 and "trials=3 must be divisible by the 4 devices" in result.stderr
  assert not (tmp_path / "e").exists()
  with pytest.raises(ValueError, match="--devices='0' must be a count >= 1 or 'all'"):
    sharding.parse_devices("0")
  with pytest.raises(ValueError, match="only 1 cpu device"):
    evaluate.evaluate(runs / "1", ["a"], evaluate.EvaluateConfig(trials=2), tmp_path / "x",
                      devices=2)


def test_two_hosts_run_equals_one_device(runs, tmp_path):
  """The main job as two processes (jax.distributed, 2 + 2 CPU devices, robots over all 4):
  one device's transitions to float rounding; only process 0 writes the run's files."""
  out = tmp_path / "two_hosts"
  codes = on_two_hosts("mpvic_jax.explore", [*TINY_EXPLORE, "--devices", "all", "--out", str(out)],
                       tmp_path)
  logs = "\n".join((tmp_path / f"process{i}.log").read_text()[-1500:] for i in range(2))
  assert codes == [0, 0], logs
  one, two = (np.load(d / "transitions.npz") for d in (runs / "1", out))
  for name in one.files:
    np.testing.assert_allclose(two[name], one[name], rtol=1e-3, atol=1e-3)
  assert json.loads((out / "config.json").read_text())["run"]["devices"] == 4
  assert '"transitions"' in (tmp_path / "process0.log").read_text()  # the summary line
  assert '"transitions"' not in (tmp_path / "process1.log").read_text()


@pytest.mark.slow
def test_two_hosts_evaluation_equals_one_device(runs, tmp_path):
  """Task a's 4 trials over two processes of 2 CPU devices: one device's time series."""
  codes = on_two_hosts("mpvic_jax.evaluate", ["--model", str(runs / "1"), *EVAL_FAST,
                                              "--devices", "all", "--out", str(tmp_path / "two")],
                       tmp_path)
  assert codes == [0, 0], (tmp_path / "process0.log").read_text()[-2000:]
  single = with_devices("mpvic_jax.evaluate", ["--model", str(runs / "1"), *EVAL_FAST,
                                               "--out", str(tmp_path / "one")])
  assert single.returncode == 0, single.stderr[-2000:]
  for variant in ("a_high", "a_low"):
    one, two = (np.genfromtxt(tmp_path / d / f"{variant}.csv", delimiter=",", names=True)
                for d in ("one", "two"))
    for name in one.dtype.names:
      np.testing.assert_allclose(two[name], one[name], rtol=1e-3, atol=1e-3, err_msg=name)
