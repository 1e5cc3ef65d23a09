"""MP4 rendering of a rollout: frames are written, decode again and show the arm moving."""

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpvic_jax.sim import render
from mpvic_jax.sim.env import EnvConfig, Excitation, ImpedanceEnv, Physics


# The test's own reader starts ffmpeg by fork + exec (write_mp4 silences that warning itself).
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_rollout_renders_to_mp4(tmp_path):
  env = ImpedanceEnv(EnvConfig(physics=Physics(backend="c"), excitation=Excitation(enabled=False)))
  state = env.reset(jax.random.PRNGKey(0)).replace(target=jnp.array([0.1, 0.0, 0.0]))
  qpos = render.record_qpos(env, state, np.full((6, 3), 800.0))
  assert qpos.shape == (7, env.mj_model.nq)
  path = render.write_mp4(env.mj_model, qpos, tmp_path / "run.mp4", width=160, height=120)
  with imageio.get_reader(path, format="FFMPEG") as reader:
    frames = np.stack([frame for frame in reader])
  assert frames.shape == (7, 120, 160, 3)
  # The arm moved 10 cm: the last frame differs visibly from the first.
  assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.5


def test_nonfinite_qpos_is_refused(tmp_path):
  env = ImpedanceEnv(EnvConfig(physics=Physics(backend="c")))
  qpos = np.zeros((2, env.mj_model.nq))
  qpos[1, 0] = np.nan
  try:
    render.write_mp4(env.mj_model, qpos, tmp_path / "x.mp4")
  except ValueError as err:
    assert "non-finite" in str(err)
  else:
    raise AssertionError("expected ValueError")
  assert not (tmp_path / "x.mp4").exists()
