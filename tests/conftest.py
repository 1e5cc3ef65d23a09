"""Shared fixtures. Environments are built and jitted once per module (compile once per shape)."""

import mpvic_jax  # noqa: F401  (sets the XLA CPU flags before JAX starts)

# isort: split

import os

import hypothesis
import pytest

# Tests stay hermetic: the CLIs' persistent compilation cache (mpvic_jax.compilation_cache) off.
os.environ["MPVIC_JAX_COMPILATION_CACHE"] = "0"

# Property tests draw the same examples on every run (derandomize), so a run's result depends only
# on the code: a CI run does not go red on a newly drawn example. To search for new failures,
# MPVIC_HYPOTHESIS_PROFILE=explore draws fresh random examples (and more of them).
hypothesis.settings.register_profile("ci", max_examples=30, deadline=None, derandomize=True)
hypothesis.settings.register_profile("dev", max_examples=15, deadline=None, derandomize=True)
hypothesis.settings.register_profile("explore", max_examples=200, deadline=None)
hypothesis.settings.load_profile(os.environ.get("MPVIC_HYPOTHESIS_PROFILE")
                                 or ("ci" if os.environ.get("CI") else "dev"))

# A tiny exploration run (CPU, C engine): 4 robots x (4 + 2) steps, a 16-wide model.
TINY_EXPLORE = ["--num-envs", "4", "--initial-steps", "4", "--round-steps", "2", "--rounds", "1",
                "--chunk-steps", "2", "--hidden", "16", "--max-epochs", "2", "--batch-size", "8",
                "--heldout-envs", "2", "--heldout-steps", "4", "--backend", "c"]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
  """The run directory of one tiny ``python -m mpvic_jax.explore`` (shared; treat as read-only)."""
  from mpvic_jax import explore as explore_cli  # pylint: disable=import-outside-toplevel
  out = tmp_path_factory.mktemp("tiny") / "run"
  assert explore_cli.main(TINY_EXPLORE + ["--out", str(out)]) == 0
  return out


def pytest_collection_modifyitems(config, items):
  """Work units of the CI command's ``--dist loadgroup``: each test file one unit (its module
  fixtures built once), except the robot tests (tests/franka/), one unit together, so no two
  stand-in robots and their 1 kHz clients share the two cores at once."""
  for item in items:
    path = item.path.relative_to(config.rootpath)
    group = "franka" if path.parts[:2] == ("tests", "franka") else path.as_posix()
    item.add_marker(pytest.mark.xdist_group(group))
