"""The calling thread's scheduling policy, kept across a block.

libfranka's connection (``franka::Robot``'s constructor) puts the calling thread on SCHED_FIFO
99 where it may (as root, or with an rtprio limit) and leaves it there. A planner on that thread
then runs in real time beside franky's own real-time control thread, and a process started from
it (the stand-in robot) inherits the policy: on a small host such a stand-in took the CPU from its
client's planner (docs/journal/robot.md, "A stand-in started after a connection ran in real
time").
"""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def kept_policy(ordinary: bool = False):
  """Restores the calling thread's scheduling policy when the block ends (where it may: raising
  a thread back to real time needs the privilege it had); ``ordinary``: the thread runs the block
  on SCHED_OTHER (lowering needs no privilege). Linux only; elsewhere nothing to do."""
  if not hasattr(os, "sched_getscheduler"):
    yield
    return
  policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
  if ordinary and policy != os.SCHED_OTHER:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
  try:
    yield
  finally:
    if os.sched_getscheduler(0) != policy or os.sched_getparam(0) != param:
      with contextlib.suppress(PermissionError):
        os.sched_setscheduler(0, policy, param)
