"""The stand-in robot: franky-sim's MuJoCo FR3 behind the libfranka protocol, plus the external
force a scenario applies to its hand and a wrist-force reading of it.

franky-sim serves its arm over the robot's own network protocol at 1 kHz, so franky (and any
libfranka client) drives it as it drives a real Franka; its state's ``O_F_ext_hat_K`` is always
zero, where a real Franka reports its sensed wrist force. This process therefore also applies the
scenario's force to the hand (``data.xfrc_applied`` of ``robot0_hand``, world frame, N: what a
person pushing does on the real arm) and sends it back, with the robot's time, as the
wrist-force reading: one UDP datagram per 1 ms tick to ``report`` on the loopback address
(``ForceReader`` receives it).

  python -m mpvic_jax.franka.standin --host 127.0.0.2 --scenario excitation --seed 0

Scenarios (``SCENARIOS``): ``none``; ``constant`` (``--force FX FY FZ``); ``excitation`` (a new
uniform force in [-f, f]^3 N every ``--hold`` s, the fine-tuning phase's random pushes);
``sinusoid`` (task a's 10 N sine at 0.2 Hz with ±5 N uniform noise per axis, from 1 s). It runs
in a process of its own (the robot is another machine: its 1 kHz loop must not share an
interpreter with JAX compiles) and stops on SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import signal
import socket
import struct
import subprocess
import sys

import numpy as np

SCENARIOS = ("none", "constant", "excitation", "sinusoid")
HAND_BODY = "robot0_hand"
READING = struct.Struct("<4d")  # robot time s, fx, fy, fz N


@dataclasses.dataclass(frozen=True)
class Scenario:
  """The external force on the hand as a function of the robot's time (validated on
  construction).

  Attributes:
    kind: one of ``SCENARIOS``.
    force: N, the constant force (``constant``) or the excitation's bound per axis.
    hold: s, how long each excitation force is held.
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
    if not (math.isfinite(self.hold) and self.hold > 0):
      raise ValueError(f"hold={self.hold} must be a finite number > 0 (seconds)")

  def force_at(self, t: float) -> np.ndarray:
    """(3,) N at robot time ``t`` s (deterministic in t and the seed)."""
    if self.kind == "constant":
      return np.asarray(self.force, float)
    if self.kind == "excitation":
      rng = np.random.default_rng([self.seed, int(t / self.hold)])
      return rng.uniform(-1.0, 1.0, 3) * np.abs(np.asarray(self.force, float))
    if self.kind == "sinusoid" and t >= self.start:
      rng = np.random.default_rng([self.seed, int(round(t * 1000))])
      wave = self.amplitude * math.sin(2 * math.pi * self.frequency * (t - self.start))
      return wave + rng.uniform(-self.noise, self.noise, 3)
    return np.zeros(3)


def serve(host: str, scenario: Scenario, report: tuple[str, int] | None = None,
          realtime: bool | float = False, ready=lambda: None) -> None:
  """Runs the stand-in robot at ``host`` until SIGTERM / SIGINT (see the module doc);
  ``ready()`` is called once clients can connect."""
  import franky_sim  # pylint: disable=import-outside-toplevel
  from franky_sim.mujoco_simulator import MujocoSimulator  # pylint: disable=import-outside-toplevel

  stop = []
  for sig in (signal.SIGTERM, signal.SIGINT):
    signal.signal(sig, lambda *_: stop.append(True))
  sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if report else None
  with MujocoSimulator(enable_visualization=False) as sim:
    sim.add_robot()
    with franky_sim.SimulationServer(sim, hostname_candidates=[host]) as server:
      hand = sim.model.body(HAND_BODY).id
      ready()
      while not stop:
        t = float(sim.data.time)
        force = scenario.force_at(t)
        sim.data.xfrc_applied[hand, :3] = force
        server.run_once(realtime)
        if sock is not None:
          sock.sendto(READING.pack(t, *force), report)
  if sock is not None:
    sock.close()


@contextlib.contextmanager
def running(host: str, scenario: Scenario = Scenario(), report: tuple[str, int] | None = None):
  """The stand-in robot at ``host`` in a process of its own while the block runs (yields the
  process); ``report``: where its wrist-force readings go (``ForceReader.address``). Raises
  ``RuntimeError`` with the process's output if it does not start."""
  args = [sys.executable, "-m", "mpvic_jax.franka.standin", "--host", host, "--scenario",
          scenario.kind, "--force", *map(str, scenario.force), "--hold", str(scenario.hold),
          "--seed", str(scenario.seed)]
  if report is not None:
    args += ["--report", f"{report[0]}:{report[1]}"]
  proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  line = proc.stdout.readline()
  if "ready" not in line:
    proc.kill()
    raise RuntimeError(f"the stand-in robot at {host} did not start: {line}{proc.stdout.read()}")
  try:
    yield proc
  finally:
    proc.terminate()
    proc.wait(timeout=30)


class ForceReader:
  """The stand-in's wrist-force readings, received on ``(host, port)`` (port 0: any free one,
  ``address`` tells which). ``latest()`` drains what arrived and returns the newest reading."""

  def __init__(self, host: str = "127.0.0.1", port: int = 0):
    self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    self._sock.bind((host, port))
    self._sock.setblocking(False)
    self._last = (0.0, np.zeros(3))

  @property
  def address(self) -> tuple[str, int]:
    return self._sock.getsockname()

  def latest(self) -> tuple[float, np.ndarray]:
    """(robot time s, force (3,) N) of the newest reading (zeros before the first)."""
    while True:
      try:
        data = self._sock.recv(READING.size)
      except BlockingIOError:
        return self._last
      t, *force = READING.unpack(data)
      self._last = (t, np.asarray(force))

  def close(self) -> None:
    self._sock.close()


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m mpvic_jax.franka.standin",
                              description=__doc__.split("\n")[0])
  p.add_argument("--host", default="127.0.0.2", help="loopback address the robot serves on")
  p.add_argument("--scenario", default="none", choices=SCENARIOS)
  p.add_argument("--force", type=float, nargs=3, default=(20.0, 20.0, 20.0),
                 help="N: constant force, or the excitation's bound per axis")
  p.add_argument("--hold", type=float, default=0.2, help="s each excitation force is held")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--report", default=None,
                 help="HOST:PORT to send the wrist-force readings to (UDP)")
  p.add_argument("--realtime", action="store_true",
                 help="pace the 1 kHz loop on the wall clock (default: as fast as it runs)")
  args = p.parse_args(argv)
  try:
    scenario = Scenario(kind=args.scenario, force=tuple(args.force), hold=args.hold,
                        seed=args.seed)
    report = None
    if args.report:
      host, port = args.report.rsplit(":", 1)
      report = (host, int(port))
  except ValueError as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  serve(args.host, scenario, report, realtime=args.realtime,
        ready=lambda: print(f"stand-in robot ready at {args.host}", flush=True))
  return 0


if __name__ == "__main__":
  sys.exit(main())
