"""Sim-to-robot transfer: the position prediction error on held-out stand-in robot data of
(i) the Panda-simulation prior alone, (ii) the prior fine-tuned on the robot, (iii) the same
model trained from scratch on the fine-tuning's robot transitions.

Two held-out sets of ``--steps`` robot steps at the prior's rate each: ``excitation``, drawn
as the fine-tuning's data (uniformly random stiffness every step, the stand-in's random
excitation) with another seed (``--seed``); and ``task-like``, of another kind: task a's force
profile (a 10 N sine at 0.2 Hz plus uniform noise in +-5 N per step) under a uniformly random
stiffness held for ``HOLD_STEPS`` steps at a time. ``--standin-gap default`` collects them on the
stand-in with its reality gap (``standin.DEFAULT_GAP``; the fine-tuning runs should have been
collected with the same), telling the robot the tool the fine-tuning told it (its config.json's
``payload_mass`` / ``payload_com``). Errors in physical units (``jobs.heldout.score``: MSE of the
ensemble-mean Δs, position m², velocity (m/s)², and the mixture's NLL).

  python experiments/transfer.py --prior PRIOR_RUN --finetuned FINETUNE_RUN [RUN ...]
      [--steps 300] [--other-priors RUN ...] [--curve N [N ...]] [--curve-seeds 2]

``--other-priors``: more simulation priors of the same rate (e.g. explored with domain
randomisation, ``explore --dr-*``) scored alone on the same held-out data, one row each.

``--curve N [N ...]``: the data-efficiency curve on the first fine-tuning run's robot
transitions: for each N, one fit from the prior (``finetune.warm_start``, as the fine-tuning's
first round) and one from scratch on the first N of them, ``--curve-seeds`` seeds each,
scored on the same held-out sets (a second table).

Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import mpvic_jax  # noqa: F401  (XLA flags first)

# isort: split

import jax
import numpy as np

from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.data import rundir
from mpvic_jax.franka import runtime, standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm
from mpvic_jax.jobs import finetune, robot_tasks
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.jobs.heldout import score
from mpvic_jax.model.dataset import dataset_from_fields

HOLD_STEPS = 5  # the task-like set holds each stiffness this many steps


def heldout_robot_data(prior_meta: dict, steps: int, seed: int, host: str,
                       gap: standin.Gap, told: tuple[float, tuple] | None = None
                       ) -> dict[str, dict]:
  """The two held-out sets (see the module doc), each a dict of the buffer's fields;
  ``told``: (kg, centre of mass m) of the tool told to the robot, as the fine-tuning told it
  (``robot_tasks.told_tool``; None: ``ArmConfig``'s)."""
  env = prior_meta["env_config"]
  loop = runtime.LoopConfig(rate=1.0 / env.env_dt, steps=steps)
  rng = np.random.default_rng(seed)
  held = {}
  reader = standin.SceneReader()
  sets = {"excitation": (finetune.excitation(loop.rate, seed, env.excitation.force_range), 1),
          "task-like": (standin.Scenario("sinusoid", hold=loop.period, start=0.0, seed=seed + 1),
                        HOLD_STEPS)}
  with standin.running(host, standin.Scenario(), reader.address, gap=gap) as robot:
    tool = {} if told is None else {"payload_mass": told[0], "payload_com": told[1]}
    arm = FrankaArm(ArmConfig(address=host, **tool), scene_reader=reader)
    with arm.impedance(np.full(3, 1500.0)) as session:
      arm.calibrate_force()  # the force offset at rest, as the fine-tuning measures it
      for name, (scenario, hold) in sets.items():
        draws = rng.uniform(env.stiffness_min, env.stiffness_max, (steps // hold + 1, 3))
        out, _ = runtime.run_loop(arm, session, lambda k, r: draws[k // hold],
                                  lambda k: np.zeros(3), loop,
                                  on_start=lambda t0: robot.episode(scenario, t0,
                                                                    steps * loop.period))
        held[name] = {f: out[f][out["valid"]] for f in buffer_lib.ALL_FIELDS}
  reader.close()
  return held


def _finetuned(run: str):
  """(model state, robot transitions, finetune settings, the tool told to the robot or None)
  of a fine-tuning run (without model/: its last round's checkpoint)."""
  ft_dir = pathlib.Path(run)
  ft_meta = json.loads((ft_dir / rundir.CONFIG_FILE).read_text())
  settings, told = ft_meta.get("finetune"), robot_tasks.told_tool(ft_meta)
  if (ft_dir / rundir.MODEL_DIR).exists():
    _, model, _ = rundir.load_model(ft_dir)
    return model, dict(np.load(ft_dir / "transitions.npz")), settings, told
  _, model, robot, rounds = finetune.last_round(ft_dir)  # a run still going (or stopped)
  print(f"{ft_dir} has no model/ yet: its checkpoint after round {rounds}")
  return model, robot, settings, told


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--prior", required=True, help="the prior's exploration run directory")
  p.add_argument("--finetuned", required=True, nargs="+",
                 help="`deploy finetune` run directories (of this prior or another of its rate): "
                      "each gives a fine-tuned row and a from-scratch row on its robot data")
  p.add_argument("--steps", type=int, default=300, help="held-out robot steps")
  p.add_argument("--other-priors", nargs="+", default=[],
                 help="more prior run directories, each scored alone on the same data")
  p.add_argument("--seed", type=int, default=12345, help="the held-out data's seed")
  p.add_argument("--host", default="127.0.0.82")
  p.add_argument("--curve", type=int, nargs="+", default=[],
                 help="robot transitions for the data-efficiency curve (each >= 500)")
  p.add_argument("--curve-seeds", type=int, default=2, help="fits per point and model")
  p.add_argument("--standin-gap", default="none", choices=list(standin.GAPS),
                 help="the stand-in's reality gap while the held-out data are collected")
  args = p.parse_args()
  ensemble, prior, meta = rundir.load_model(args.prior)
  predict = jax.jit(ensemble.predict)
  models = [("prior alone", predict, prior)]
  for run in args.other_priors:
    other_ensemble, other, other_meta = rundir.load_model(run)
    if other_meta["env_config"].env_dt != meta["env_config"].env_dt:
      p.error(f"--other-priors {run}: env_dt {other_meta['env_config'].env_dt} s, not the "
              f"prior's {meta['env_config'].env_dt} s")
    models.append((f"prior alone: {run}", jax.jit(other_ensemble.predict), other))
  runs = [(run, *_finetuned(run)) for run in args.finetuned]
  c = ensemble.config
  for n in args.curve:  # before the robot moves
    if not c.batch_size <= n - c.holdout_size(n) or n > len(runs[0][2]["obs"]):
      p.error(f"--curve {n} must leave a minibatch ({c.batch_size}) after the holdout and be at "
              f"most the {len(runs[0][2]['obs'])} robot transitions of {runs[0][0]}")
  # the tool each fine-tuning told the robot (none kept before it was: ArmConfig's)
  told = {run[4] or (ArmConfig.payload_mass, ArmConfig.payload_com) for run in runs}
  if len(told) > 1:
    p.error(f"--finetuned runs told the robot different payloads {sorted(told)}: one at a time")
  held = heldout_robot_data(meta, args.steps, args.seed, args.host,
                            standin.GAPS[args.standin_gap], told.pop())
  for i, (run, finetuned, robot, _, _) in enumerate(runs):
    name = "" if len(runs) == 1 else f": {run}"
    scratch, fit = ensemble.fit(ensemble.init(jax.random.PRNGKey(7)),
                                dataset_from_fields(robot, prior.takes_prev_stiffness, xp=np),
                                jax.random.PRNGKey(8))
    models += [(f"prior fine-tuned{name}", predict, finetuned),
               (f"from scratch{name}", predict, scratch)]
    print(f"{run}: fine-tuned on {len(robot['obs'])} robot transitions; scratch fit "
          f"{fit['epochs']} epochs")
  rows = []
  for set_name, data in held.items():
    table = [{"heldout": set_name, "model": name, **score(fn, model, data)}
             for name, fn, model in models]
    print(f"held-out set {set_name!r}: {len(data['obs'])} robot transitions")
    print_table(table, [("model", "model", "s"), ("mse_pos", "pos MSE m²", ".3e"),
                        ("mse_vel", "vel MSE (m/s)²", ".3e"), ("nll", "NLL", ".2f")])
    rows += table
  curve = learning_curve(ensemble, prior, runs[0][2], held, predict, args.curve,
                         args.curve_seeds)
  if curve:
    print_table(curve, [("steps", "robot steps", "d"), ("seed", "seed", "d"),
                        ("prior_mse_pos", "from prior: pos MSE m²", ".3e"),
                        ("scratch_mse_pos", "from scratch: pos MSE m²", ".3e"),
                        ("prior_mse_vel", "from prior: vel MSE", ".3e"),
                        ("scratch_mse_vel", "from scratch: vel MSE", ".3e"),
                        ("prior_epochs", "epochs", "d"), ("scratch_epochs", "epochs", "d")])
  print(json.dumps({"experiment": "transfer", **device_info(), "prior": args.prior,
                    "other_priors": args.other_priors, "standin_gap": args.standin_gap,
                    "heldout": {k: len(v["obs"]) for k, v in held.items()},
                    "finetuned": [{"run": run, "robot_transitions": len(robot["obs"]),
                                   "finetune": settings} for run, _, robot, settings, _ in runs],
                    "rows": rows, "curve": curve}))


def learning_curve(ensemble, prior, robot: dict, held: dict, predict, sizes: list[int],
                   seeds: int) -> list[dict]:
  """Per size N and seed: the scores on each held-out set of a fit from the prior and of one
  from scratch on the first N robot transitions (every fit padded to the largest N: one
  compile); keys ``prior_mse_pos`` etc. for the excitation set, ``prior_task-like_mse_pos`` etc.
  for the other."""
  rows = []
  for n in sizes:
    subset = dataset_from_fields({f: v[:n] for f, v in robot.items()},
                                 prior.takes_prev_stiffness, xp=np)
    for seed in range(seeds):
      warm, warm_fit = ensemble.fit(finetune.warm_start(ensemble, prior), subset,
                                    jax.random.PRNGKey(100 + seed),
                                    capacity=max(sizes), refit_normaliser=False)
      cold, cold_fit = ensemble.fit(ensemble.init(jax.random.PRNGKey(200 + seed)), subset,
                                    jax.random.PRNGKey(300 + seed), capacity=max(sizes))
      row = {"steps": n, "seed": seed, "prior_epochs": warm_fit["epochs"],
             "scratch_epochs": cold_fit["epochs"]}
      for name, model in (("prior", warm), ("scratch", cold)):
        for set_name, data in held.items():
          tag = name if set_name == "excitation" else f"{name}_{set_name}"
          row.update({f"{tag}_{k}": v for k, v in score(predict, model, data).items()})
      rows.append(row)
      print(f"curve: {n} steps, seed {seed}: position MSE from the prior "
            f"{row['prior_mse_pos']:.3e}, from scratch {row['scratch_mse_pos']:.3e} "
            f"(task-like: {row['prior_task-like_mse_pos']:.3e} / "
            f"{row['scratch_task-like_mse_pos']:.3e})", flush=True)
  return rows


if __name__ == "__main__":
  main()
