"""The XLA CPU flags mpvic_jax sets on import: appended unless chosen, and in effect here."""

import os
import subprocess
import sys
import textwrap

import pytest

from mpvic_jax import _xla_flags, platform

# An ensemble's forward pass and the mean over its members, as the 'mean' planner computes it:
# the shape YNNPACK fused into one slow subgraph (docs/journal/speed.md, "YNNPACK fusions off").
MEMBER_MEAN = textwrap.dedent("""
    import jax, jax.numpy as jnp
    def member_mean(x, w1, w2):
      h = jnp.einsum("bni,bio->bno", x, w1)
      h = h * jax.nn.sigmoid(h)
      return jnp.mean(jnp.einsum("bni,bio->bno", h, w2), axis=0)
    args = (jnp.ones((5, 200, 15)), jnp.ones((5, 15, 128)), jnp.ones((5, 128, 6)))
    hlo = jax.jit(member_mean).lower(*args).compile().as_text()
""")


def _env_without_xla_flags(**extra):
  """This process's environment without XLA_FLAGS or MPVIC_KEEP_XLA_FLAGS, CPU only, plus
  ``extra``."""
  return {**{k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MPVIC_KEEP_XLA_FLAGS")},
          "JAX_PLATFORMS": "cpu", **extra}


@pytest.mark.parametrize("flags, expected", [
    ("", "--xla_backend_optimization_level=2 --xla_cpu_experimental_ynn_fusion_type="),
    ("--xla_backend_optimization_level=3",
     "--xla_backend_optimization_level=3 --xla_cpu_experimental_ynn_fusion_type="),
    (" --xla_cpu_experimental_ynn_fusion_type=dot --foo=1 ",
     "--xla_cpu_experimental_ynn_fusion_type=dot --foo=1 --xla_backend_optimization_level=2"),
])
def test_defaults_are_appended_unless_chosen(flags, expected):
  assert _xla_flags.with_default_flags(flags) == expected
  assert _xla_flags.with_default_flags(expected) == expected  # idempotent


@pytest.mark.skipif(not platform.is_cpu(), reason="CPU backend flags")
def test_no_ynnpack_fusion_here_but_one_without_the_defaults():
  """In this process (mpvic_jax imported first, conftest) the member mean compiles without a
  YNNPACK fusion; in a process that keeps XLA's own defaults it compiles with one, so the flag,
  not the program, is what removes it."""
  scope = {}
  exec(MEMBER_MEAN, scope)  # pylint: disable=exec-used
  assert "__ynn_fusion" not in scope["hlo"]
  env = _env_without_xla_flags(MPVIC_KEEP_XLA_FLAGS="1")
  plain = subprocess.run([sys.executable, "-c", MEMBER_MEAN + "print('__ynn_fusion' in hlo)"],
                         env=env, capture_output=True, text=True, timeout=300, check=True)
  assert plain.stdout.strip().splitlines()[-1] == "True", plain.stdout + plain.stderr


def test_importing_after_jax_started_warns_with_the_flags_that_missed():
  code = ("import warnings, jax; jax.numpy.ones(1)\n"
          "with warnings.catch_warnings(record=True) as caught:\n"
          "  warnings.simplefilter('always'); import mpvic_jax\n"
          "print([str(w.message) for w in caught if w.category is RuntimeWarning])")
  env = _env_without_xla_flags(XLA_FLAGS="--xla_backend_optimization_level=1")
  out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300, check=True).stdout.strip().splitlines()[-1]
  assert "after JAX initialised" in out and "(--xla_cpu_experimental_ynn_fusion_type=)" in out, out
