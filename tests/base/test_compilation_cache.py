"""The CLIs' persistent compilation cache: a fresh process writes compiled programs into it,
the next one reads them back (a cache hit), and the opt-out writes nothing."""

import json
import os
import subprocess
import sys

PROGRAM = r"""
import json, time
import mpvic_jax
import jax
from jax._src import monitoring
from mpvic_jax.compilation_cache import enable_compilation_cache
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.model import analytic
from mpvic_jax.model.dataset import dataset_from_transitions
hits = []
monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None)
directory = enable_compilation_cache()
ensemble = ProbabilisticEnsemble(EnsembleConfig(hidden_sizes=(32, 32)))
state = ensemble.init(jax.random.PRNGKey(0))
data = dataset_from_transitions(*analytic.noisy_transitions(jax.random.PRNGKey(1), 600,
                                                            [1e-3] * 3 + [1e-2] * 3))
bootstrap = ensemble.bootstrap_indices(jax.random.PRNGKey(2), 600)
new, _ = jax.jit(ensemble.train_epoch)(state, data, bootstrap, jax.random.PRNGKey(3))
print(json.dumps({"directory": None if directory is None else str(directory), "hits": len(hits),
                  "kernel": float(jax.tree.leaves(new.params)[0].ravel()[0])}))
"""


def run(env):
  out = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True,
                       timeout=600, check=True)
  return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_hits_the_cache_and_gets_the_same_numbers(tmp_path):
  env = {k: v for k, v in os.environ.items()
         if k not in ("MPVIC_JAX_COMPILATION_CACHE", "JAX_COMPILATION_CACHE_DIR")}
  env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
  first = run(env)
  directory = tmp_path / "xdg" / "mpvic_jax" / "xla"
  assert first["directory"] == str(directory) and first["hits"] == 0
  assert any(directory.iterdir())  # the epoch's program was written
  second = run(env)
  assert second["hits"] >= 1 and second["kernel"] == first["kernel"]


def test_opt_out_writes_nothing(tmp_path):
  env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"), MPVIC_JAX_COMPILATION_CACHE="0")
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  result = run(env)
  assert result["directory"] is None and not (tmp_path / "xdg").exists()
