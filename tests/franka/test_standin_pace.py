"""The stand-in robot's process: in a motion its clock waits for its client (lockstep, as a real
Franka gets a command from a real-time client every tick), and it stops when its parent dies."""

import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

import franky  # noqa: E402

from mpvic_jax.franka import standin  # noqa: E402
from mpvic_jax.franka.arm import ArmConfig, FrankaArm  # noqa: E402

HOST = "127.0.0.64"
ORPHAN_HOST = "127.0.0.65"
RT_HOST = "127.0.0.67"
ROOT = pathlib.Path(__file__).resolve().parents[2]


def python(code: str) -> subprocess.Popen:
  """``code`` in a Python process of its own (its stdout a pipe of text lines)."""
  return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def robot_clock_over(reader: standin.SceneReader, wall: float) -> float:
  """Robot seconds the stand-in's clock advances over ``wall`` s of wall time."""
  t0 = reader.latest()[0]
  time.sleep(wall)
  return reader.latest()[0] - t0


def exited(pid: int) -> bool:
  """The process is gone or a zombie (an orphan whose new parent has not reaped it yet)."""
  try:
    return pathlib.Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] in "ZX"
  except FileNotFoundError:
    return True


def test_in_a_motion_the_robot_clock_waits_for_its_client():
  """A client in franky's impedance tracker (its own process) keeps the clock near real time;
  the client stopped (SIGSTOP: a client starved of CPU), the clock all but stops too (one tick
  per ``COMMAND_WAIT`` s), where a free-running stand-in went on at 1 kHz or faster."""
  reader = standin.SceneReader()
  with standin.running(HOST, report=reader.address):
    client = python(f"""
        import time
        from mpvic_jax.franka.arm import ArmConfig, FrankaArm
        arm = FrankaArm(ArmConfig(address={HOST!r}))
        with arm.impedance([1000.0] * 3):
          print("moving", flush=True)
          time.sleep(120)
        """)
    try:
      line = client.stdout.readline()
      if "moving" not in line:
        client.kill()  # its output to the end, without waiting out its sleep
        pytest.fail(line + client.stdout.read())
      live = robot_clock_over(reader, 1.0)
      client.send_signal(signal.SIGSTOP)
      time.sleep(0.3)  # the last commands in flight
      stopped = robot_clock_over(reader, 1.0)
    finally:
      client.kill()
      client.wait()
  reader.close()
  assert live > 0.3  # the stand-in keeps pace with a live client
  assert stopped <= 2 * 1e-3 / standin.COMMAND_WAIT + 2e-3  # ~10 ticks in 1 s wall


def test_the_standin_stops_when_its_parent_dies():
  parent = python(f"""
      import time
      from mpvic_jax.franka import standin
      with standin.running({ORPHAN_HOST!r}) as robot:
        print(robot.proc.pid, flush=True)
        time.sleep(120)
      """)
  line = parent.stdout.readline()
  assert line.strip().isdigit(), line + parent.stdout.read()
  pid = int(line)
  assert not exited(pid)
  os.kill(parent.pid, signal.SIGKILL)  # no cleanup runs in the parent
  parent.wait()
  deadline = time.monotonic() + 10.0
  while not exited(pid) and time.monotonic() < deadline:
    time.sleep(0.1)
  if not exited(pid):
    os.kill(pid, signal.SIGKILL)
    pytest.fail("the stand-in robot outlived its parent by 10 s")


def test_a_standin_started_from_a_real_time_thread_runs_on_the_ordinary_scheduler():
  """libfranka's connection puts the calling thread on SCHED_FIFO 99 where it can, and a
  process started from that thread inherits its policy: such a stand-in took the CPU from the
  client's planner (task a after task e in one `deploy run`: plans 2-3x slower, 10 missed in a
  row). Every thread of the stand-in runs on the ordinary scheduler; the caller's policy is
  restored."""
  if not hasattr(os, "sched_setscheduler"):
    pytest.skip("no POSIX scheduling policies here")
  try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
  except PermissionError:
    pytest.skip("no privilege for a real-time policy here")
  try:
    with standin.running(RT_HOST) as robot:
      restored = os.sched_getscheduler(0)
      tasks = pathlib.Path(f"/proc/{robot.proc.pid}/task").iterdir()
      policies = {int(t.name): os.sched_getscheduler(int(t.name)) for t in tasks}
  finally:
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
  assert restored == os.SCHED_FIFO
  assert len(policies) > 1 and set(policies.values()) == {os.SCHED_OTHER}, policies


def test_connecting_keeps_the_callers_scheduling_policy():
  """libfranka's connection puts the calling thread on SCHED_FIFO 99 where it may and leaves it
  there (the planner on that thread then ran in real time, and a stand-in started from it too);
  ``FrankaArm`` keeps the caller's policy."""
  if not hasattr(os, "sched_getscheduler"):
    pytest.skip("no POSIX scheduling policies here")
  policy = lambda: (os.sched_getscheduler(0), os.sched_getparam(0))  # noqa: E731
  before = policy()
  with standin.running(RT_HOST):
    arm = FrankaArm(ArmConfig(address=RT_HOST))
    kept = policy()
    arm.close()
    del arm  # one client at a time
    raw = franky.Robot(RT_HOST, realtime_config=franky.RealtimeConfig.Ignore)  # for contrast
    raised = policy() != before
    del raw
    os.sched_setscheduler(0, *before)
  if not raised:
    pytest.skip("libfranka may not raise this thread's policy here (no privilege)")
  assert kept == before
