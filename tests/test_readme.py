"""The README's "jitted function API" examples run as written, at test sizes.

Each Python block of that section is executed in one namespace, in the README's order, after
shrinking its sizes (every shrink must still find its text, so a README edit that drops one fails
here instead of silently running the full size). The names the README leaves to the reader (an
observation, a force, a target, a key, model inputs, per-robot planner states) are given before
the block that uses them. The block that starts one JAX device per CPU core must run before JAX
starts; it and the devices examples live in docs/devices.md, `test_sharding` runs those paths."""

import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"
N = 8  # robots instead of the README's 1024

# (a line the block starts with, [(README text, test-size text), ...]); in README order
SHRINK = [
    ("import mpvic_jax", [("num_envs=1024", f"num_envs={N}"),
                          ("(20, 1024, 3)", f"(20, {N}, 3)")]),
    ("from mpvic_jax.data import buffer", [("EnsembleConfig())",
                                       "EnsembleConfig(hidden_sizes=(32, 32), batch_size=32, "
                                       "max_epochs=3))")]),
    ("from mpvic_jax import tasks", [('task="a", alpha_r=0.1)',
                                      'task="a", alpha_r=0.1, duration=1.0)'),
                                     ("20, k))(key)", "2, k))(key)")]),
    ("def hold_z", []),
    ("@tasks.register", [("duration=2.0", "duration=1.0"), ("4, k))(key)", "2, k))(key)")]),
]


def api_blocks() -> list[str]:
  text = README.read_text()
  section = text.split("### The jitted function API", 1)[1].split("\n### ", 1)[0]
  return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_readme_api_examples_run_with_the_shapes_they_state():
  blocks = api_blocks()
  assert len(blocks) == len(SHRINK) and all(
      block.startswith(first) for block, (first, _) in zip(blocks, SHRINK)), (
      "README's API blocks changed: update SHRINK")
  ns: dict = {}
  for block, (first, shrinks) in zip(blocks, SHRINK):
    if shrinks is None:
      continue
    for readme_text, small in shrinks:
      assert readme_text in block, f"README block no longer has {readme_text!r}"
      block = block.replace(readme_text, small)
    if first == "from mpvic_jax.data import buffer":  # what the README leaves to the reader
      tr = ns["tr"]
      ns.update(x=jnp.zeros((7, 15)), obs=tr.obs[0, 0], force=tr.force[0, 0],
                target=tr.target[0, 0], key=jax.random.PRNGKey(3))
    exec(compile(block, str(README), "exec"), ns)  # pylint: disable=exec-used

    if first == "import mpvic_jax":  # the shapes the README's comments state
      tr = ns["tr"]
      assert tr.obs.shape == (20, N, 6) and tr.next_obs.shape == (20, N, 6)
      assert tr.stiffness.shape == (20, N, 3) and tr.valid.shape == (20, N)
      np.testing.assert_allclose(tr.stiffness, 800.0)
    elif first == "from mpvic_jax.data import buffer":
      assert ns["mean"].shape == ns["var"].shape == (5, 7, 6)
      assert (ns["var"] > 0).all()
      k = ns["k"]
      assert k.shape == (3,) and np.isfinite(k).all()
      bounds = ns["planner"].config.cem
      assert ((k >= np.asarray(bounds.lower)) & (k <= np.asarray(bounds.upper))).all()
    elif first == "from mpvic_jax import tasks":
      assert ns["state"].obs.shape == (12,)
      assert ns["out"]["stiffness_x"].shape == (10, 2)  # 1 s of 10 Hz steps, 2 trials
    elif first == "def hold_z":  # a cost of the reader's own plans within the planner's bounds
      k = ns["k"]
      assert k.shape == (3,) and np.isfinite(k).all() and (k >= 0).all() and (k <= 3000).all()
    elif first == "@tasks.register":  # the new task runs, and its force acts on the arm
      out = ns["out"]
      assert out["stiffness_x"].shape == (10, 2) and ns["press"].spec.name == "press"
      # the force of the step ahead: none for steps 0-3, the push from step 4's observation on
      np.testing.assert_allclose(out["force_z"][:4], 0.0)
      np.testing.assert_allclose(out["force_z"][4:], -5.0)
      assert (out["dpos_z"][-1] < 0).all()  # pushed down from home
