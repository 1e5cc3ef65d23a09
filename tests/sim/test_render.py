"""MP4 rendering of a rollout: frames are written, decode again and show the arm moving."""

import os
import subprocess
import sys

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


def test_a_machine_without_gl_gets_one_clear_line_per_video_and_survives(tmp_path):
  # The GPU image has no libEGL: MuJoCo falls back to glfw, which has no display there. A fresh
  # interpreter, since MUJOCO_GL is read when mujoco is imported. Two videos, as a job of two
  # variants writes: a second renderer after glfw's failure aborts the process (exit 134) unless
  # write_mp4_or_warn stops trying.
  script = ("import mujoco, numpy as np\n"
            "from mpvic_jax.sim import render\n"
            "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><joint/>"
            "<geom size=\".1\"/></body></worldbody></mujoco>')\n"
            f"print(render.write_mp4_or_warn(m, np.zeros((2, m.nq)), r'{tmp_path / 'x.mp4'}'))\n"
            f"print(render.write_mp4_or_warn(m, np.zeros((2, m.nq)), r'{tmp_path / 'y.mp4'}'))\n"
            "print('survived')\n")
  env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
  env["MUJOCO_GL"] = "glfw"
  done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                        timeout=120)
  assert done.returncode == 0, done.stderr[-2000:]
  assert done.stdout.split() == ["False", "False", "survived"]
  assert "GLFWError" not in done.stderr and "Warning" not in done.stderr
  assert "x.mp4 not written" in done.stderr and "MUJOCO_GL=egl" in done.stderr
  assert "y.mp4 not written (no OpenGL in this process: MUJOCO_GL is glfw)" in done.stderr
  assert not (tmp_path / "x.mp4").exists() and not (tmp_path / "y.mp4").exists()
