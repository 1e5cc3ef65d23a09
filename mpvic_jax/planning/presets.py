"""The planners the jobs build: the paper's CEM presets over an env's stiffness bounds, and the
task planner (eq. (7) cost) that deep MPVIC and PETS run on the tasks.

``env_config`` arguments are any config with ``stiffness_min`` / ``stiffness_max`` (N/m), e.g.
``sim.env.EnvConfig``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mpvic_jax.planning import cem, mpc

if TYPE_CHECKING:
  from mpvic_jax.sim.env import EnvConfig

CEM_PRESETS = {"simulation": cem.CEMConfig.simulation, "real_robot": cem.CEMConfig.real_robot}

# The task planner's propagation and CEM sampler at the stiffness bounds (docs/tasks.md, "The
# ensemble mean for the tasks"): TS-inf's sampled aleatoric noise holds K up at rest and flattens
# the cost over high K; PETS's 'cap' slows K's rise from near K_min.
TASK_PROPAGATION = "mean"
TASK_BOUND_HANDLING = "truncate"
# The task planner's warm start keeps PETS's middle of the bounds for its new last step: 'last'
# kept simulated rests more compliant, but on the stand-in robot (the real-robot preset, 'cap')
# it held K low under force too (docs/tasks.md, "Every rest window").
TASK_SHIFT_FILL = "middle"


def check_cem_preset(preset: str) -> None:
  if preset not in CEM_PRESETS:
    raise ValueError(f"cem_preset={preset!r} must be one of {tuple(CEM_PRESETS)}")


def cem_config_for(preset: str, env_config: EnvConfig,
                   fixed: tuple[float | None, ...] | None = None,
                   bound_handling: str = "truncate", shift_fill: str = "middle") -> cem.CEMConfig:
  """The CEM preset (a key of ``CEM_PRESETS``) over the env's stiffness bounds on every axis,
  holding the ``fixed`` axes (N/m, None = optimised), with the sampler ``bound_handling``
  (``cem.BOUND_HANDLING``) and the warm start's ``shift_fill`` (``cem.SHIFT_FILLS``), for plans
  batched over robots inside a jitted episode or chunk (exploration, task evaluation, PETS).

  Its loops stay rolled on every backend: a batched plan's iteration is large, so unrolling
  (``CEMConfig``'s choice on accelerators, which pays off for one robot's plan latency) only
  multiplies the compile time of the program around it."""
  check_cem_preset(preset)
  return CEM_PRESETS[preset](lower=(env_config.stiffness_min,) * 3,
                             upper=(env_config.stiffness_max,) * 3, fixed=fixed,
                             bound_handling=bound_handling, shift_fill=shift_fill,
                             unroll=False)


def tracking_planner(ensemble, env_config, cem_preset: str, particles: int,
                     fixed: tuple[float | None, ...] | None = None,
                     bound_handling: str = TASK_BOUND_HANDLING,
                     propagation: str = TASK_PROPAGATION,
                     shift_fill: str = TASK_SHIFT_FILL) -> mpc.MPVICPlanner:
  """The task planner: eq. (7) cost, ``propagation`` ('ts_inf' with ``particles``), the CEM
  preset over the env's stiffness bounds with the task's ``fixed`` axes, the sampler
  ``bound_handling`` and the warm start's ``shift_fill`` (deep MPVIC's and PETS's)."""
  return mpc.MPVICPlanner(ensemble, mpc.tracking_cost, mpc.PlannerConfig(
      cem=cem_config_for(cem_preset, env_config, fixed, bound_handling, shift_fill),
      particles=particles, propagation=propagation))
