"""Why the arm was stopped: one exception per cause, each raised after the arm was stopped
compliantly (``ImpedanceSession.soften``, or the robot's own stop). ``runtime.run_loop``
attaches the loop's steps before the stop (``ArmStop.transitions`` and ``.stats``, its own
return layout; the last step marked invalid), so a caller keeps them."""

from __future__ import annotations


class ArmStop(RuntimeError):
  """The arm was stopped compliantly; ``transitions`` / ``stats``: the loop's steps before the
  stop, where a loop ran (else None)."""
  transitions: dict | None = None
  stats: dict | None = None


class ForceLimitError(ArmStop):
  """The wrist force exceeded ``ArmConfig.force_limit`` (the loop's check, or the robot's 1 kHz
  reaction on the tracker's motion)."""


class WorkspaceError(ArmStop):
  """The measured TCP left the workspace box by more than ``ArmConfig.workspace_margin``."""


class RobotFaultError(ArmStop):
  """The robot stopped the motion itself (a reflex, an error) or its controller raised."""


class StaleStateError(ArmStop):
  """The robot's state stopped updating for longer than ``ArmConfig.stale_limit``."""


class PlannerStallError(ArmStop):
  """``LoopConfig.max_missed_plans`` plans in a row missed their deadline."""


class WatchdogError(ArmStop):
  """The loop stopped commanding the arm for longer than ``LoopConfig.watchdog_periods``."""
