"""mpvic_jax: deep model predictive variable impedance control in JAX, MuJoCo and MJX.

Importing the package sets XLA's CPU optimisation level to 2 (see ``mpvic_jax._xla_flags``),
so import ``mpvic_jax`` before running any JAX computation.
"""

from mpvic_jax._xla_flags import apply_default_xla_flags as _apply_default_xla_flags

_apply_default_xla_flags()

__version__ = "0.1.0"
