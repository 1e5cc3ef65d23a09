"""Is franky's filtered stiffness a hidden state of the robot model?

franky's tracker moves its gains to each new setting with a first-order filter
(``gains_time_constant``, 0.1 s: half a 5 Hz step), so the motion of one step depends on the
stiffness of the step before, which the model's input ``[s, K, f, s_r]`` does not hold. This
fits the same ensemble twice on the same simulated transitions of the robot prior (the FR3 under
franky's law at 1 kHz, 5 Hz steps, MuJoCo's C engine; half the robots under a random K every
step, half holding each for ``--hold`` steps): once on today's 15 inputs, once with the
last step's commanded stiffness ``K_prev`` appended (18), and scores both on two held-out sets:
``excitation`` (drawn as the training's first half: uniformly random K every step, another
seed) and
``task-like`` (another kind: task a's force profile, a 10 N sine at 0.2 Hz plus U(+-5 N) per
step, with each random K held ``--hold`` steps, so K_prev = K mostly). ``--gains-time-constant``
sets the tracker's filter in the simulated robot (franky's default 0.1 s).

  python experiments/hidden_gains.py [--robots 64] [--steps 120] [--hold 5] [--seed 0]
      [--gains-time-constant 0.1]

Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np

from mpvic_jax import tasks
from mpvic_jax._checks import require_positive_int
from mpvic_jax.jobs import heldout
from mpvic_jax.jobs.explore import EXPLORE_MODEL
from mpvic_jax.model.dataset import Dataset, dataset_from_fields
from mpvic_jax.model.ensemble import ProbabilisticEnsemble
from mpvic_jax.sim.env import EnvConfig, ImpedanceEnv
from mpvic_jax.sim.env_config import robot_prior


def collect(env: ImpedanceEnv, key, robots: int, steps: int, hold: int, task: bool) -> dict:
  """(steps - 1) * robots transitions with each robot's commanded K of the step before: the
  excitation's (``task`` False) or task a's forces (from the first step, a random phase)."""
  k_reset, k_stiff = jax.random.split(key)
  c = env.config
  draws = -(-steps // hold)
  stiffness = jax.random.uniform(k_stiff, (draws, robots, 3), minval=c.stiffness_min,
                                 maxval=c.stiffness_max)
  stiffness = jnp.repeat(stiffness, hold, axis=0)[:steps]
  if task:  # as the main job's task-a held-out set, under this schedule
    config = tasks.TaskConfig(task="a", duration=steps * c.env_dt, rest_s=0.0, random_phase=True,
                              env=dataclasses.replace(c, num_envs=1))
    tr = heldout.task_transitions(config, k_reset, stiffness)
  else:
    _, tr = jax.jit(env.rollout)(env.reset_batch(k_reset, robots), stiffness)
    tr = tr._asdict()
  tr = {field: np.asarray(a) for field, a in tr.items()}
  valid = tr["valid"][1:] & tr["valid"][:-1]  # a divergence reset breaks the K_prev chain
  out = {f: tr[f][1:][valid] for f in ("obs", "stiffness", "force", "target", "next_obs")}
  return {**out, "prev_stiffness": tr["stiffness"][:-1][valid]}


def dataset(d: dict, with_prev: bool) -> Dataset:
  """The model's dataset of ``collect``'s transitions, with K_prev as the last 3 inputs or not."""
  return dataset_from_fields(d, with_prev, xp=np)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--robots", type=int, default=64)
  parser.add_argument("--steps", type=int, default=120, help="training steps per robot")
  parser.add_argument("--hold", type=int, default=5, help="held-K set: steps each K is held")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--gains-time-constant", type=float, default=None,
                      help="s, the tracker's gains filter (default: the robot prior's)")
  args = parser.parse_args()
  try:  # before anything is simulated
    for name in ("robots", "steps", "hold"):
      require_positive_int(name, getattr(args, name))
    if args.robots < 2 or args.steps < 2:
      raise ValueError(f"robots={args.robots} and steps={args.steps} must be >= 2 (two halves; "
                       f"K_prev needs a step before)")
  except ValueError as err:
    parser.error(str(err))
  config = EnvConfig(**robot_prior("fr3")).with_backend("c")
  if args.gains_time_constant is not None:
    config = dataclasses.replace(config, tracker=dataclasses.replace(
        config.tracker, gains_time_constant=args.gains_time_constant))
  env = ImpedanceEnv(config)
  key = jax.random.PRNGKey(args.seed)
  k_train, k_ex, k_held, k_fit = jax.random.split(key, 4)
  t0 = time.perf_counter()
  # Half the robots draw K every step, half hold each K ``--hold`` steps, so the training states
  # cover the displacements a held K reaches (random K every step stays near home).
  k_every, k_hold = jax.random.split(k_train)
  parts = [collect(env, k_every, args.robots // 2, args.steps, 1, task=False),
           collect(env, k_hold, args.robots // 2, args.steps, args.hold, task=False)]
  train = {f: np.concatenate([part[f] for part in parts]) for f in parts[0]}
  held = {"excitation": collect(env, k_ex, 16, 40, 1, task=False),
          "task-like": collect(env, k_held, 16, 40, args.hold, task=True)}
  print(f"collected {len(train['obs'])} training transitions in {time.perf_counter() - t0:.0f} s",
        flush=True)
  rows, out = [], {}
  for with_prev in (False, True):
    ensemble = ProbabilisticEnsemble(
        dataclasses.replace(EXPLORE_MODEL, input_dim=18 if with_prev else 15))
    state, _ = ensemble.fit(ensemble.init(k_fit), dataset(train, with_prev), k_fit)
    name = "[s, K, f, s_r, K_prev]" if with_prev else "[s, K, f, s_r] (today)"
    scores = {}
    for set_name, d in held.items():
      data = dataset(d, with_prev)
      mean, _ = jax.jit(ensemble.predict)(state, data.inputs)
      err = (np.asarray(mean).mean(axis=0) - np.asarray(data.targets)) ** 2
      scores[set_name] = float(err[:, :3].mean())
    rows.append((name, scores))
    out["prev" if with_prev else "today"] = scores
  print(f"\n{'model input':28s}" + "".join(f"{s + ' pos MSE m^2':>24s}" for s in held))
  for name, scores in rows:
    print(f"{name:28s}" + "".join(f"{v:24.3e}" for v in scores.values()))
  print(json.dumps({"experiment": "hidden_gains", "robots": args.robots, "steps": args.steps,
                    "hold": args.hold, "seed": args.seed,
                    "gains_time_constant": config.tracker.gains_time_constant, **out}))


if __name__ == "__main__":
  main()
