"""mpvic_jax: deep model predictive variable impedance control in JAX, MuJoCo and MJX.

Importing the package sets XLA's CPU optimisation level to 2 (see ``mpvic_jax._xla_flags``) and
``MUJOCO_GL=egl`` unless set, so import ``mpvic_jax`` before JAX computes or MuJoCo is imported.
"""

import os as _os

from mpvic_jax._xla_flags import apply_default_xla_flags as _apply_default_xla_flags

_apply_default_xla_flags()
# Headless rendering: MuJoCo picks its GL backend when it is first imported (EGL works on CPU
# machines through Mesa and on NVIDIA GPUs; MUJOCO_GL=osmesa is the alternative).
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
