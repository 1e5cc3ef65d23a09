"""What the stand-in robot reports in its robot state, as a real Franka does: the wrist-force
estimate ``O_F_ext_hat_K`` and the faults a test injects.

franky-sim 1.0.4 reports ``O_F_ext_hat_K`` as zeros and never leaves the move mode on its own.
``ReportedState(link)`` takes over the state franky-sim's robot server sends each 1 ms tick
(``link``: its ``FrankaRobotServer``) and adds:

- the force on the hand in libfranka's convention: ``O_F_ext_hat_K[:3]`` is the force the robot
  exerts on its environment, expressed in the base frame, i.e. minus the force acting on the hand
  (libfranka issue #26: a hand pulled along +z reads negative z; franka_ros issue #254);
- a reflex (``trip_reflex``), as libfranka sees one: the move answered ``kReflexAborted``, the
  robot mode ``Reflex`` and the ``cartesian_reflex`` flag in the state's errors until the client's
  automatic error recovery clears them.
"""

from __future__ import annotations

import numpy as np

# The index of ``cartesian_reflex`` in libfranka's 41 error flags (franka/errors.h order).
CARTESIAN_REFLEX = 7
ERRORS = 41


class ReportedState:
  """The robot state the stand-in sends (see the module doc); ``force`` (3,) N acting on the
  hand is what the next states report (negated, libfranka's sign)."""

  def __init__(self, link):
    # pylint: disable=import-outside-toplevel  (franky-sim is the stand-in process's only)
    from franky_sim import franka_robot_protocol as protocol
    self._link, self._protocol = link, protocol
    self.force, self.reflex = np.zeros(3), False
    link._get_state_bytes = self._state_bytes  # pylint: disable=protected-access
    recover = protocol.AutomaticErrorRecoveryCommand.handle

    def recovered(command, server):  # the client's recover_from_errors clears the reflex
      self.reflex = False
      recover(command, server)
    protocol.AutomaticErrorRecoveryCommand.handle = recovered

  def _state_bytes(self) -> bytes:
    state = self._link.robot_state.replace(
        O_F_ext_hat_K=(*(-self.force).tolist(), 0.0, 0.0, 0.0))
    if self.reflex:
      flags = tuple(i == CARTESIAN_REFLEX for i in range(ERRORS))
      state = state.replace(robot_mode=self._protocol.RobotMode.kReflex, errors=flags,
                            reflex_reason=flags)
    return state.pack_state()

  def trip_reflex(self) -> None:
    """A Cartesian reflex now: the running move aborted (libfranka raises its ``ControlException``
    "motion aborted by reflex! ["cartesian_reflex"]"), the arm held where it is."""
    link, p = self._link, self._protocol
    if link.current_motion_id:
      # pylint: disable=protected-access  (franky-sim 1.0.4 keeps the socket private)
      p.BaseCommand.send_response(link._tcp_socket, p.RobotCommand.kMove, link.current_motion_id,
                                  p.MoveStatus.kReflexAborted)
      link.reset_current_motion_id()
    link.stop_motion(send_preemption_signal=False)
    self.reflex = True
