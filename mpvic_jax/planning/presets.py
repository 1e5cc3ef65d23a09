"""How the jobs' planners are set: ``PlannerSettings`` (one config, nested in every job that plans:
``evaluate``, the robot tasks, PETS, exploration), the paper's CEM presets over an env's stiffness
bounds, and the task planner (eq. (7) cost) that deep MPVIC and PETS run on the tasks.

``env_config`` arguments are any config with ``stiffness_min`` / ``stiffness_max`` (N/m), e.g.
``sim.env.EnvConfig``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from mpvic_jax._checks import as_config, require_float, require_positive_int
from mpvic_jax.planning import cem, mpc

if TYPE_CHECKING:
  from mpvic_jax.sim.env import EnvConfig

CEM_PRESETS = {"simulation": cem.CEMConfig.simulation, "real_robot": cem.CEMConfig.real_robot}

# The task planner's propagation and CEM sampler at the stiffness bounds (docs/journal/tasks.md,
# "The
# ensemble mean for the tasks"): TS-inf's sampled aleatoric noise holds K up at rest and flattens
# the cost over high K; PETS's 'cap' slows K's rise from near K_min.
TASK_PROPAGATION = "mean"
TASK_BOUND_HANDLING = "truncate"
# The task planner's warm start keeps PETS's middle of the bounds for its new last step: 'last'
# kept simulated rests more compliant, but on the stand-in robot (the real-robot preset, 'cap')
# it held K low under force too (docs/journal/tasks.md, "Every rest window").
TASK_SHIFT_FILL = "middle"


def check_cem_preset(preset: str) -> None:
  if preset not in CEM_PRESETS:
    raise ValueError(f"cem_preset={preset!r} must be one of {tuple(CEM_PRESETS)}")


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
  """How a job's planner plans (validated on construction); ``cem_config`` and
  ``tracking_planner`` turn it into the planner over an env's stiffness bounds. Each job nests
  one, with its own defaults where they differ from these (the task planner's in simulation).

  Attributes:
    cem_preset: a key of ``CEM_PRESETS``: 'simulation' (the paper's, 200/40/0.1/10/5) or
      'real_robot' (64/32/0.5/5/5).
    particles: TS-inf particles per sequence (the paper's PETS setting is 20); used with
      ``propagation='ts_inf'`` only.
    propagation: ``mpc.PROPAGATIONS``: 'mean' (the ensemble's mean prediction, every member on
      every sequence) or 'ts_inf' (the paper's trajectory sampling with ``particles``).
    bound_handling: the CEM sampler at the stiffness bounds (``cem.BOUND_HANDLING``): 'truncate'
      or PETS's 'cap'.
    shift_fill: what the warm start puts in its new last step (``cem.SHIFT_FILLS``).
    start_stiffness: N/m, the first plan's CEM mean on every free axis (a compliant start);
      None: the middle of the bounds.
    apply: which stiffness a plan applies (``mpc.APPLY_MODES``): the refined CEM mean's first
      step, or the cheapest sampled sequence's ('best').
    initial_std: N/m, the CEM's standard deviation at the start of every plan on each axis;
      None: a quarter of the bounds' range (PETS). Smaller, a plan near K_min samples less far
      above it.
  """
  cem_preset: str = "simulation"
  particles: int = 5
  propagation: str = TASK_PROPAGATION
  bound_handling: str = TASK_BOUND_HANDLING
  shift_fill: str = TASK_SHIFT_FILL
  start_stiffness: float | None = None
  apply: str = "mean"
  initial_std: float | None = None

  def __post_init__(self):
    check_cem_preset(self.cem_preset)
    require_positive_int("particles", self.particles)
    mpc.check_propagation(self.propagation)
    cem.check_bound_handling(self.bound_handling)
    if self.shift_fill not in cem.SHIFT_FILLS:
      raise ValueError(f"shift_fill={self.shift_fill!r} must be one of {cem.SHIFT_FILLS}")
    if self.start_stiffness is not None:
      require_float("start_stiffness", self.start_stiffness, 0.0, unit=" (N/m)")
    if self.apply not in mpc.APPLY_MODES:
      raise ValueError(f"apply={self.apply!r} must be one of {mpc.APPLY_MODES}")
    if self.initial_std is not None:
      require_float("initial_std", self.initial_std, 0.0, low_open=True, unit=" (N/m)")

  @property
  def label(self) -> str:
    """How the planner rolls out its model, for logs: 'ensemble mean' or 'TS-inf, P = 5'."""
    return "ensemble mean" if self.propagation == "mean" else f"TS-inf, P = {self.particles}"

  def cem_config(self, env_config: EnvConfig,
                 fixed: tuple[float | None, ...] | None = None) -> cem.CEMConfig:
    """The CEM preset over the env's stiffness bounds on every axis, holding the ``fixed`` axes
    (N/m, None = optimised), for plans batched over robots inside a jitted episode or chunk
    (exploration, task evaluation, PETS).

    Its loops stay rolled on every backend: a batched plan's iteration is large, so unrolling
    (``CEMConfig``'s choice on accelerators, which pays off for one robot's plan latency) only
    multiplies the compile time of the program around it."""
    return CEM_PRESETS[self.cem_preset](
        lower=(env_config.stiffness_min,) * 3, upper=(env_config.stiffness_max,) * 3,
        fixed=fixed, bound_handling=self.bound_handling, shift_fill=self.shift_fill,
        initial_std=None if self.initial_std is None else (self.initial_std,) * 3, unroll=False)

  def planner_config(self, env_config: EnvConfig,
                     fixed: tuple[float | None, ...] | None = None) -> mpc.PlannerConfig:
    """``mpc.PlannerConfig`` of these settings over the env's bounds with the ``fixed`` axes."""
    return mpc.PlannerConfig(cem=self.cem_config(env_config, fixed), particles=self.particles,
                             propagation=self.propagation, apply=self.apply)


def tracking_planner(ensemble, env_config, settings: PlannerSettings,
                     fixed: tuple[float | None, ...] | None = None) -> mpc.MPVICPlanner:
  """The task planner (deep MPVIC's and PETS's): eq. (7) cost, ``settings`` over the env's
  stiffness bounds with the task's ``fixed`` axes."""
  return mpc.MPVICPlanner(ensemble, mpc.tracking_cost, settings.planner_config(env_config, fixed))


# The curiosity planner of exploration and of the fine-tuning's 'curiosity' rounds: the paper's
# robot preset (a run of a few minutes on 2 cores; the robot's 5 Hz), applying the cheapest sampled
# sequence (it learns faster on the CPU default run than the CEM mean, whose elites of a
# two-sided objective land between its modes: docs/journal/exploration.md).
CURIOSITY_PLANNER = PlannerSettings(cem_preset="real_robot", apply="best")
# The curiosity planner's settings: the exploration cost is the members' disagreement, so the
# ensemble's mean is its only propagation (no TS-inf particles).
CURIOSITY_FIELDS = ("cem_preset", "bound_handling", "shift_fill", "start_stiffness", "apply",
                    "initial_std")


def require_curiosity(name: str, value) -> PlannerSettings:
  """``value`` as ``PlannerSettings`` (``_checks.as_config``) of a curiosity planner: its
  propagation must be 'mean'."""
  settings = as_config(name, value, PlannerSettings)
  if settings.propagation != "mean":
    raise ValueError(f"{name}.propagation={settings.propagation!r}: the exploration cost needs "
                     f"'mean' (the members' disagreement)")
  return settings
