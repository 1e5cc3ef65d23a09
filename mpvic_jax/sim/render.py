"""Rendering rollouts to MP4 with MuJoCo's renderer (``mpvic_jax`` sets MUJOCO_GL=egl by default).

``record_qpos`` steps one robot of an env and keeps its joint positions after every env step;
``write_mp4`` renders such a sequence of qpos from a scene camera.
"""

from __future__ import annotations

import os
import pathlib
import sys
import warnings

import imageio.v2 as imageio
import jax
import mujoco
import numpy as np

from mpvic_jax.sim.env import EnvState, ImpedanceEnv


def record_qpos(env: ImpedanceEnv, state: EnvState, stiffness: np.ndarray) -> np.ndarray:
  """Rolls one (unbatched) robot with stiffness (T, 3); returns qpos (T + 1, nq), the start
  first."""
  stiffness = np.asarray(stiffness, np.float32)
  if stiffness.ndim != 2 or stiffness.shape[1] != 3 or len(stiffness) < 1:
    raise ValueError(f"stiffness shape {stiffness.shape} must be (T >= 1, 3)")

  def body(s, k):
    s, _ = env.step(s, k)
    return s, env.physics.qpos(s.physics)

  _, qpos = jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(state, stiffness)
  start = np.asarray(env.physics.qpos(state.physics))[None]
  return np.concatenate([start, np.asarray(qpos)], axis=0)


def write_mp4(model: mujoco.MjModel, qpos: np.ndarray, path: str | os.PathLike, fps: float = 10.0,
              width: int = 640, height: int = 480, camera: str = "scene/side") -> pathlib.Path:
  """Renders qpos (T, nq) from ``camera`` into an H.264 MP4 at ``path``; returns the path."""
  qpos = np.asarray(qpos, np.float64)
  if qpos.ndim != 2 or qpos.shape[1] != model.nq:
    raise ValueError(f"qpos shape {qpos.shape} must be (T, nq={model.nq})")
  if not np.isfinite(qpos).all():
    raise ValueError("qpos contains non-finite values; refusing to render a diverged rollout")
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  data = mujoco.MjData(model)
  with warnings.catch_warnings():
    # imageio starts ffmpeg by fork + exec, which JAX's at-fork hook warns of; the child execs
    # ffmpeg at once and runs no JAX code, so that deadlock cannot happen.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
    # Without a display glfw warns twice before MuJoCo raises; the raise (and write_mp4_or_warn's
    # message) says what is missing, so glfw's own warnings are noise.
    warnings.filterwarnings("ignore", module="glfw")
    with mujoco.Renderer(model, height, width) as renderer, imageio.get_writer(
        path, fps=fps, codec="libx264", macro_block_size=1, ffmpeg_log_level="error") as writer:
      for frame_qpos in qpos:
        data.qpos[:] = frame_qpos
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=camera)
        writer.append_data(renderer.render())
  return path


# Why this process cannot render, once a renderer failed for want of OpenGL: MuJoCo aborts the
# whole process (a C++ abort, not an exception) when a second renderer is made after glfw failed
# without a display, which would lose what a job writes after its first video.
_no_gl: str | None = None


def write_mp4_or_warn(model: mujoco.MjModel, qpos: np.ndarray, path: str | os.PathLike,
                      **kwargs) -> bool:
  """``write_mp4`` for jobs whose other outputs matter more: on a machine without GL or ffmpeg
  (or for a diverged rollout) it prints why no video was written and returns False. After one
  OpenGL failure it tries no more renderers in this process (a second one would abort it)."""
  global _no_gl  # pylint: disable=global-statement
  name = pathlib.Path(path).name
  if _no_gl is not None:
    print(f"{name} not written (no OpenGL in this process: {_no_gl}); every other output is "
          f"saved", file=sys.stderr)
    return False
  try:
    write_mp4(model, qpos, path, **kwargs)
  except Exception as err:  # pylint: disable=broad-except
    hint = ""
    if "OpenGL" in str(err) or "GL" in type(err).__name__:
      gl = os.environ.get("MUJOCO_GL", "unset (glfw, needs a display)")
      _no_gl = f"MUJOCO_GL is {gl}"
      hint = (f"; MUJOCO_GL is {gl}: without a display install libEGL (MUJOCO_GL=egl) or OSMesa "
              "(MUJOCO_GL=osmesa)")
    print(f"{name} not written ({type(err).__name__}: {err}{hint}); every other output is "
          f"saved", file=sys.stderr)
    return False
  return True
