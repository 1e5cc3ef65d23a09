"""mpvic_jax: deep model predictive variable impedance control in JAX, MuJoCo and MJX.

Importing the package sets two XLA CPU flags (optimisation level 2, no YNNPACK fusions; see
``mpvic_jax._xla_flags``) and ``MUJOCO_GL=egl`` (unless set, and only where libEGL exists), so
import ``mpvic_jax`` before JAX computes or MuJoCo is imported.
"""

import ctypes.util as _ctypes_util
import os as _os

from mpvic_jax._xla_flags import apply_default_xla_flags as _apply_default_xla_flags

_apply_default_xla_flags()
# Headless rendering: MuJoCo picks its GL backend when it is first imported (EGL works on CPU
# machines through Mesa and on NVIDIA GPUs; MUJOCO_GL=osmesa is the alternative). Only where
# libEGL exists: with MUJOCO_GL=egl and no libEGL, importing mujoco itself fails.
if "MUJOCO_GL" not in _os.environ and _ctypes_util.find_library("EGL"):
  _os.environ["MUJOCO_GL"] = "egl"

__version__ = "0.1.0"
