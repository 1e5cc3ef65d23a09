"""What the stand-in robot applies and how it differs from the simulated robot: the external
force of a ``Scenario`` on its hand and its reality ``Gap`` (both validated on construction), and
the gap as command-line flags (``gap_args``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mpvic_jax.franka import scenes

SCENARIOS = ("none", "constant", "excitation", "sinusoid")


@dataclasses.dataclass(frozen=True)
class Scenario:
  """The external force on the hand as a function of the robot's time (validated on
  construction).

  Attributes:
    kind: one of ``SCENARIOS``.
    force: N, the constant force (``constant``) or the excitation's bound per axis.
    hold: s, how long each excitation force (and each sinusoid noise draw) is held.
    amplitude, frequency, noise, start: the sinusoid's N, Hz, N and s.
    seed: the excitation's and the noise's seed.
  """
  kind: str = "none"
  force: tuple[float, float, float] = (0.0, 0.0, 0.0)
  hold: float = 0.2
  amplitude: float = 10.0
  frequency: float = 0.2
  noise: float = 5.0
  start: float = 1.0
  seed: int = 0

  def __post_init__(self):
    if self.kind not in SCENARIOS:
      raise ValueError(f"scenario={self.kind!r} must be one of {SCENARIOS}")
    if len(self.force) != 3 or not all(math.isfinite(f) for f in self.force):
      raise ValueError(f"force={self.force} must be three finite numbers, N")
    for name in ("hold", "amplitude", "frequency", "noise", "start"):
      value = getattr(self, name)
      if not (math.isfinite(value) and value >= 0 and (value > 0 or name != "hold")):
        raise ValueError(f"{name}={value} must be a finite number "
                         f"{'> 0' if name == 'hold' else '>= 0'}")

  def draw(self, t: float) -> np.ndarray:
    """(3,) the uniform draw in [-1, 1] of the hold period holding robot time ``t`` s
    (deterministic in the period and the seed)."""
    rng = np.random.default_rng([self.seed, int(math.floor(t / self.hold))])
    return rng.uniform(-1.0, 1.0, 3)

  def force_at(self, t: float, draw: np.ndarray | None = None) -> np.ndarray:
    """(3,) N at robot time ``t`` s; ``draw``: ``self.draw(t)`` where the caller has it."""
    if self.kind == "constant":
      return np.asarray(self.force, float)
    if self.kind in ("excitation", "sinusoid"):
      draw = self.draw(t) if draw is None else draw
    if self.kind == "excitation":
      return draw * np.abs(np.asarray(self.force, float))
    if self.kind == "sinusoid" and t >= self.start - 1e-9:
      wave = self.amplitude * math.sin(2 * math.pi * self.frequency * (t - self.start))
      return wave + self.noise * draw
    return np.zeros(3)


@dataclasses.dataclass(frozen=True)
class Gap:
  """The stand-in's reality gap: how its robot differs from franky-sim's FR3, which the robot
  prior simulates (validated on construction; ``Gap()`` is none).

  Attributes:
    payload: kg carried at the hand's centre of mass, unknown to franky-sim's gravity
      compensation (its URDF), as an unannounced tool: it sags the arm and the wrist-force
      reading carries its weight, less the load told to the robot (``ArmConfig.payload_mass``).
    friction_scale, damping_scale: the arm joints' dry friction and viscous damping times these.
    force_bias: (3,) N added to every wrist-force reading (an uncalibrated sensor).
    force_noise: N, standard deviation of Gaussian noise on each reading, per axis.
    torque_noise: N m, standard deviation of Gaussian noise on each joint's torque, every tick.
    seed: the noises' seed.
  """
  payload: float = 0.0
  friction_scale: float = 1.0
  damping_scale: float = 1.0
  force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
  force_noise: float = 0.0
  torque_noise: float = 0.0
  seed: int = 0

  def __post_init__(self):
    bounds = {"payload": (0.0, 3.0), "friction_scale": (0.0, 5.0),
              "damping_scale": (0.0, 10.0), "force_noise": (0.0, 10.0),
              "torque_noise": (0.0, 2.0)}
    for name, (low, high) in bounds.items():
      value = getattr(self, name)
      if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name}={value!r} must be a finite number in [{low}, {high}]")
    if len(self.force_bias) != 3 or not all(math.isfinite(f) and abs(f) <= 20.0
                                            for f in self.force_bias):
      raise ValueError(f"force_bias={self.force_bias} must be three finite numbers in "
                       f"[-20, 20] N")

  def apply(self, model) -> None:
    """Puts the payload, friction and damping into franky-sim's model (before it runs)."""
    model.body_mass[model.body(scenes.HAND_BODY).id] += self.payload
    arm = [model.joint(f"robot0_fr3_joint{i}").dofadr[0] for i in range(1, 8)]
    model.dof_frictionloss[arm] *= self.friction_scale
    model.dof_damping[arm] *= self.damping_scale


# The documented gap of ``experiments/robot_transfer.sh``: a 0.3 kg tool, joints 30% stickier
# and 50% more damped than the model's, a wrist sensor off by about 1 N with 0.3 N of noise,
# torque noise of 0.05 N m per tick.
DEFAULT_GAP = Gap(payload=0.3, friction_scale=1.3, damping_scale=1.5,
                  force_bias=(0.6, -0.4, 0.8), force_noise=0.3, torque_noise=0.05)
GAPS = {"none": Gap(), "default": DEFAULT_GAP}  # by name, for the command lines


def gap_args(gap: Gap) -> list[str]:
  """The command-line flags of ``gap`` (``main``'s)."""
  return ["--payload", str(gap.payload), "--friction-scale", str(gap.friction_scale),
          "--damping-scale", str(gap.damping_scale), "--force-bias", *map(str, gap.force_bias),
          "--force-noise", str(gap.force_noise), "--torque-noise", str(gap.torque_noise),
          "--gap-seed", str(gap.seed)]
