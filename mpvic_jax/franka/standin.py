"""The stand-in robot: franky-sim's MuJoCo FR3 behind the libfranka protocol, plus the external
force of a scenario on its hand, the objects of a task's scene, and a wrist-force reading.

franky-sim serves its arm over the robot's own network protocol at 1 kHz, so franky (and any
libfranka client) drives it as it drives a real Franka. This process applies the scenario's force
to the hand (``data.xfrc_applied`` of ``robot0_hand``, world frame, N: what a person pushing does
on the real arm) and adds the scene's objects (``scenes``: task d's tray and boxes, task e's
drawer). Its robot state reports the wrist force where a real Franka does
(``standin_state.ReportedState``: ``O_F_ext_hat_K``, libfranka's frame and sign): the applied
force plus the objects' contact force on the hand (low-passed with a 20 ms time constant, as a
force sensor's filter would) and the weight of the gap's payload less the load told to the robot
(``set_load``: a real arm's estimate is its joint torques less its model's, so an unannounced
tool reads as its weight), with the gap's bias and noise. What a real arm does not report goes
to ``report`` on the loopback address, one UDP datagram per 1 ms tick (``SceneReader``): the
robot's time, the force actually on the hand (the stand-in's ground truth, for tests and
experiments) and the scene's measure (the drawer's opening, m). Times are the robot's clock
(``state.time`` of franky). A client can also inject a fault (``Standin.fault``): a reflex, or the
state stream stalled for a while.

  python -m mpvic_jax.franka.standin --host 127.0.0.2 --scenario excitation --seed 0

Scenarios (``SCENARIOS``): ``none``; ``constant`` (``--force FX FY FZ``); ``excitation`` (a new
uniform force in [-f, f]^3 N every ``--hold`` s, the fine-tuning phase's random pushes);
``sinusoid`` (task a's 10 N sine at 0.2 Hz plus uniform noise in ±5 N per axis, drawn anew every
``--hold`` s, from ``start`` s). A client starts an episode (``Standin.episode``: UDP to the
control port the process prints) with a scenario whose clock starts at a given robot time, box
drops at given times and offsets from the TCP, and optionally a recording of the scene's joint
positions (for a video); the scene's objects are reset then. It runs in a process of its own (the
robot is another machine: its 1 kHz loop must not share an interpreter with JAX compiles) and
stops on SIGTERM / SIGINT or when the process that started it ends. In a motion it steps in
lockstep with its client (``_Pace``); between motions at most at real time.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import pathlib
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from mpvic_jax.franka import scenes, scheduling, standin_state
from mpvic_jax.franka.scenario import DEFAULT_GAP, GAPS, SCENARIOS, Gap, Scenario, gap_args  # noqa: F401  (re-exported: the stand-in's settings)

READING = struct.Struct("<5d")  # robot time s, the force on the hand fx, fy, fz N, the measure
FAULTS = ("reflex", "stall")
CONTACT_FILTER_S = 0.02  # s, the contact force's low-pass time constant
RECORD_FPS = 10.0  # the recording's frames per s (the model's steps at 10 Hz)
# s: an episode's schedule runs this far ahead of the loop's steps, so each change of the force
# (at a step boundary when its hold is the loop's period) is in place before the reading that
# starts the step (a reading may be a tick older than the robot state the loop waited for).
FORCE_LEAD = 0.002
# s of wall clock the stand-in waits, in a motion, for the client's command to the state it sent
# before it steps without one (a client gone or stalled that long).
COMMAND_WAIT = 0.1


class _Pace:
  """The stand-in's pace. In a motion it steps in lockstep with its client: after each state it
  waits (up to ``COMMAND_WAIT`` s) for the client's command to it, as a real Franka gets one from
  a real-time client every tick, so a client starved of CPU on a loaded machine slows the
  robot's clock instead of leaving its last torque on for the ticks it missed. Between motions
  it runs at most at real time, so an idle robot leaves the CPU to its client's planner."""

  def __init__(self, link):
    from franky_sim.franka_robot_server import ControlMode  # pylint: disable=import-outside-toplevel
    self._link, self._idle = link, ControlMode.IDLE
    self._ticks, self._wall = 0, time.monotonic()

  def after_tick(self) -> None:
    link = self._link
    # pylint: disable=protected-access  (franky-sim 1.0.4 exposes neither the mode nor the socket)
    udp = link._FrankaServer__udp_socket
    if udp is not None and link._FrankaRobotServer__control_mode != self._idle:
      select.select([udp], [], [], COMMAND_WAIT)
      self._ticks, self._wall = 0, time.monotonic()
      return
    self._ticks += 1
    ahead = 1e-3 * self._ticks - (time.monotonic() - self._wall)
    if ahead > 0.002:  # sleeps in a few ms at a time: a sleep per 1 ms tick would overshoot
      time.sleep(ahead)


class _Forces:
  """A scenario's force from robot time ``origin`` until ``until`` (zero outside), its random
  draw made once per hold period (not at every tick of the 1 kHz loop)."""

  def __init__(self, scenario: Scenario, origin: float = 0.0, until: float = math.inf):
    self.scenario, self.origin, self.until = scenario, origin, until
    self._period, self._draw = None, None

  def at(self, t: float) -> np.ndarray:
    s, local = self.scenario, t - self.origin
    if not self.origin <= t < self.until:  # the episode not begun (its start may lie ahead) or over
      return np.zeros(3)
    period = math.floor(local / s.hold)
    if period != self._period:
      self._period, self._draw = period, s.draw(local)
    return s.force_at(local, self._draw)


def serve(host: str, scenario: Scenario, report: tuple[str, int] | None = None,
          realtime: bool | float = False, scene: str = "none", ready=lambda port: None,
          gap: Gap = Gap()) -> None:
  """Runs the stand-in robot at ``host`` until SIGTERM / SIGINT (see the module doc), with the
  reality ``gap``; ``ready(control_port)`` is called once clients can connect."""
  import franky_sim  # pylint: disable=import-outside-toplevel
  import mujoco  # pylint: disable=import-outside-toplevel
  from franky_sim.mujoco_simulator import MujocoSimulator  # pylint: disable=import-outside-toplevel

  stop = []
  for sig in (signal.SIGTERM, signal.SIGINT):
    signal.signal(sig, lambda *_: stop.append(True))
  sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if report else None
  control = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
  control.bind((host, 0))
  control.setblocking(False)
  forces, drops, record = _Forces(scenario), [], None
  with MujocoSimulator(enable_visualization=False) as sim:
    arm = sim.add_robot()
    scenes.add(sim, scene)
    with franky_sim.SimulationServer(sim, hostname_candidates=[host]) as server:
      model, data = sim.model, sim.data
      gap.apply(model)
      noise = np.random.default_rng(gap.seed)
      arm_dofs = [model.joint(f"robot0_fr3_joint{i}").dofadr[0] for i in range(1, 8)]
      if gap.torque_noise:  # on the joints' passive force: franky-sim sets qfrc_applied itself
        def torque_noise(m, d):
          d.qfrc_passive[arm_dofs] += noise.normal(0.0, gap.torque_noise, 7)
        mujoco.set_mjcb_passive(torque_noise)
      bias = np.asarray(gap.force_bias, float)
      objects = scenes.SceneObjects(model, scene)
      objects.reset(data)
      hand = model.body(scenes.HAND_BODY).id
      contact, blend = np.zeros(3), 1.0 - math.exp(-model.opt.timestep / CONTACT_FILTER_S)
      # The robot's clock (franky's ``state.time``): the state messages sent, one per 1 ms tick
      # from the first client's connection on (franky-sim 1.0.4 counts them in this field).
      link = server.robot_servers[0]
      pace, parent = _Pace(link), os.getppid()
      reported = standin_state.ReportedState(link)
      ready(control.getsockname()[1])
      while not stop and os.getppid() == parent:  # an orphan (its parent killed) stops too
        t = 1e-3 * link._FrankaServer__message_id  # pylint: disable=protected-access
        with contextlib.suppress(BlockingIOError):
          message = json.loads(control.recv(65536))
          if "fault" in message:
            if message["fault"] == "reflex":
              reported.trip_reflex()
            else:  # the state stream stalls: nothing stepped, nothing sent
              time.sleep(message["seconds"])
            continue
          _save(record)
          objects.reset(data)
          given = message["scenario"]
          origin, until = message["origin"], message["origin"] + message["duration"]
          forces = _Forces(Scenario(**{**given, "force": tuple(given["force"])}), origin, until)
          drops = sorted((origin + at, box, offset)
                         for box, (at, offset) in enumerate(message["drops"]) if at < until)
          record = ({"path": message["record"], "until": until, "next": t, "frames": []}
                    if message["record"] else None)
        while drops and t >= drops[0][0]:
          _, box, offset = drops.pop(0)
          objects.drop(data, box, offset)
        force = forces.at(t)
        data.xfrc_applied[hand, :3] = force
        server.run_once(realtime)
        contact += blend * (objects.hand_contact_force(data) - contact)
        if record is not None and t >= record["next"]:
          record["frames"].append(data.qpos.copy())
          record["next"] += 1.0 / RECORD_FPS
          if t >= record["until"]:
            record = _save(record)
        # The payload's weight, less the load told to the robot (franky-sim's set_load, which
        # its gravity compensation carries): what a real arm's torque-based estimate reads.
        sensed = force + contact + bias + (gap.payload - arm.m_load) * model.opt.gravity
        if gap.force_noise:
          sensed = sensed + noise.normal(0.0, gap.force_noise, 3)
        reported.force = sensed  # the next state's O_F_ext_hat_K
        if sock is not None:
          sock.sendto(READING.pack(t, *(force + contact), objects.measure(data)), report)
        if not realtime:
          pace.after_tick()
  _save(record)
  mujoco.set_mjcb_passive(None)
  if sock is not None:
    sock.close()
  control.close()


def _save(record: dict | None) -> None:
  """Writes a recording's qpos frames (frames, nq) to its path (``.npy``)."""
  if record is not None and record["frames"]:
    path = pathlib.Path(record["path"])
    np.save(path.with_suffix(".tmp.npy"), np.stack(record["frames"]))
    path.with_suffix(".tmp.npy").replace(path)  # whole or not at all


@dataclasses.dataclass
class Standin:
  """A running stand-in robot (``running``): its process and its control address."""
  proc: subprocess.Popen
  control: tuple[str, int]

  def fault(self, kind: str, seconds: float = 0.0) -> None:
    """Injects a fault of ``FAULTS`` at the stand-in's next tick: 'reflex' (the move aborted by a
    Cartesian reflex, ``standin_state.ReportedState.trip_reflex``) or 'stall' (no tick, no state
    for ``seconds`` of wall clock: a frozen robot state)."""
    if kind not in FAULTS:
      raise ValueError(f"fault={kind!r} must be one of {FAULTS}")
    self._send({"fault": kind, "seconds": float(seconds)})

  def reset_scene(self) -> None:
    """The scene's objects back to their start (taken up at the next tick), no force."""
    self.episode(Scenario(), 0.0, 0.0)

  def _send(self, message: dict) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
      sock.sendto(json.dumps(message).encode(), self.control)

  def episode(self, scenario: Scenario, origin: float, duration: float, drops=(),
              record=None) -> None:
    """An episode of ``duration`` s from robot time ``origin`` s (a loop's first step): the
    scene reset, then ``scenario``'s force on its own clock from ``origin - FORCE_LEAD`` until
    ``origin + duration`` (none after), box i set down at ``drops[i] = (t s after origin,
    (dx, dy, dz) m from the TCP)``, and with ``record`` (a ``.npy`` path) the scene's qpos at
    ``RECORD_FPS`` written there at the episode's end."""
    message = {"scenario": dataclasses.asdict(scenario), "origin": float(origin) - FORCE_LEAD,
               "duration": float(duration) + FORCE_LEAD,
               "drops": [[float(at), [float(v) for v in offset]] for at, offset in drops],
               "record": str(record) if record else None}
    self._send(message)


@contextlib.contextmanager
def running(host: str, scenario: Scenario = Scenario(), report: tuple[str, int] | None = None,
            scene: str = "none", gap: Gap = Gap()):
  """The stand-in robot at ``host`` in a process of its own while the block runs (yields its
  ``Standin``); ``report``: where its side channel goes (``SceneReader.address``);
  ``scene``: ``scenes.SCENES``; ``gap``: its reality gap. Raises ``RuntimeError`` with the
  process's output if it does not start."""
  scenes.check_scene(scene)
  args = [sys.executable, "-m", "mpvic_jax.franka.standin", "--host", host, "--scenario",
          scenario.kind, "--force", *map(str, scenario.force), "--hold", str(scenario.hold),
          "--seed", str(scenario.seed), "--scene", scene, *gap_args(gap)]
  if report is not None:
    args += ["--report", f"{report[0]}:{report[1]}"]
  with scheduling.kept_policy(ordinary=True):  # not the real time libfranka may have left us in
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  line = proc.stdout.readline()
  if "ready" not in line:
    proc.kill()
    raise RuntimeError(f"the stand-in robot at {host} did not start: {line}{proc.stdout.read()}")
  try:
    yield Standin(proc, (host, int(line.rsplit("control port", 1)[1].strip(" )\n"))))
  finally:
    proc.terminate()
    try:
      proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
      proc.kill()
      proc.wait()


class SceneReader:
  """The stand-in's side channel (what a real Franka does not report), received on ``(host,
  port)`` (port 0: any free one, ``address`` tells which) by a thread of its own, so none is lost
  to a full socket buffer while the caller waits. ``latest()`` is the newest datagram: the
  robot's time, the force on the hand (the ground truth, without the gap's bias and noise) and
  the scene's measure, replaced as one."""

  def __init__(self, host: str = "127.0.0.1", port: int = 0):
    self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    self._sock.bind((host, port))
    self._sock.settimeout(0.05)
    self._last = (0.0, np.zeros(3), 0.0)
    self._open = True
    self._thread = threading.Thread(target=self._receive, daemon=True)
    self._thread.start()

  @property
  def address(self) -> tuple[str, int]:
    return self._sock.getsockname()

  def _receive(self) -> None:
    while self._open:
      try:
        data = self._sock.recv(READING.size)
      except (socket.timeout, OSError):
        continue
      t, *force, measure = READING.unpack(data)
      self._last = (t, np.asarray(force), measure)

  def latest(self) -> tuple[float, np.ndarray, float]:
    """(robot time s, force (3,) N, the scene's measure) of the newest reading (zeros before the
    first)."""
    return self._last

  def close(self) -> None:
    self._open = False
    self._thread.join(timeout=1.0)
    self._sock.close()


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.franka.standin",
                              description=" ".join(__doc__.split("\n\n")[0].split()),
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--host", default="127.0.0.2", help="loopback address the robot serves on")
  p.add_argument("--scenario", default="none", choices=SCENARIOS,
                 help="the external force on the hand")
  p.add_argument("--force", type=float, nargs=3, default=(20.0, 20.0, 20.0),
                 help="N: constant force, or the excitation's bound per axis")
  p.add_argument("--hold", type=float, default=0.2, help="s each excitation force is held")
  p.add_argument("--seed", type=int, default=0, help="the excitation's seed")
  p.add_argument("--scene", default="none", choices=scenes.SCENES,
                 help="objects beside the arm: task d's tray, task e's drawer")
  p.add_argument("--report", default=None,
                 help="HOST:PORT to send the wrist-force readings to (UDP)")
  none = Gap()
  g = p.add_argument_group("the reality gap (standin.Gap; defaults: none)")
  g.add_argument("--payload", type=float, default=none.payload, help="kg at the hand")
  g.add_argument("--friction-scale", type=float, default=none.friction_scale,
                 help="x the joints' dry friction")
  g.add_argument("--damping-scale", type=float, default=none.damping_scale,
                 help="x the joints' viscous damping")
  g.add_argument("--force-bias", type=float, nargs=3, default=none.force_bias,
                 help="N added to each wrist-force reading")
  g.add_argument("--force-noise", type=float, default=none.force_noise,
                 help="N, the readings' noise per axis")
  g.add_argument("--torque-noise", type=float, default=none.torque_noise,
                 help="N m, noise on each joint's torque every tick")
  g.add_argument("--gap-seed", type=int, default=none.seed, help="the noises' seed")
  p.add_argument("--realtime", action="store_true",
                 help="pace the 1 kHz loop on the wall clock (else: in a motion in lockstep with "
                      "the client's commands, between motions at most real time)")
  args = p.parse_args(argv)
  try:
    scenario = Scenario(kind=args.scenario, force=tuple(args.force), hold=args.hold,
                        seed=args.seed)
    gap = Gap(payload=args.payload, friction_scale=args.friction_scale,
              damping_scale=args.damping_scale, force_bias=tuple(args.force_bias),
              force_noise=args.force_noise, torque_noise=args.torque_noise, seed=args.gap_seed)
    report = None
    if args.report:
      host, port = args.report.rsplit(":", 1)
      report = (host, int(port))
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  serve(args.host, scenario, report, realtime=args.realtime, scene=args.scene,
        ready=lambda port: print(f"stand-in robot ready at {args.host} (control port {port})",
                                 flush=True), gap=gap)
  return 0


if __name__ == "__main__":
  sys.exit(main())
