"""Sim-to-robot transfer: the position prediction error on held-out stand-in robot data of
(i) the Panda-simulation prior alone, (ii) the prior fine-tuned on the robot, (iii) the same
model trained from scratch on the fine-tuning's robot transitions.

The held-out data: ``--steps`` robot steps at the prior's rate under uniformly random stiffness
and the stand-in's random excitation with another seed (``--seed``) than the fine-tuning's, so
other forces. Errors in physical units (``jobs.heldout.score``: MSE of the ensemble-mean Δs,
position m², velocity (m/s)², and the mixture's NLL).

  python experiments/transfer.py --prior PRIOR_RUN --finetuned FINETUNE_RUN [RUN ...]
      [--steps 300] [--other-priors RUN ...]

``--other-priors``: more simulation priors of the same rate (e.g. explored with domain
randomisation, ``explore --dr-*``) scored alone on the same held-out data, one row each.

Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import mpvic_jax  # noqa: F401  (XLA flags first)

import jax
import numpy as np

from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.data import rundir
from mpvic_jax.franka import runtime, standin
from mpvic_jax.franka.arm import ArmConfig, FrankaArm
from mpvic_jax.jobs.benchmarking import device_info, print_table
from mpvic_jax.jobs import finetune
from mpvic_jax.jobs.heldout import score
from mpvic_jax.model.dataset import dataset_from_transitions


def heldout_robot_data(prior_meta: dict, steps: int, seed: int, host: str) -> dict:
  env = prior_meta["env_config"]
  loop = runtime.LoopConfig(rate=1.0 / env.env_dt, steps=steps)
  rng = np.random.default_rng(seed)
  reader = standin.ForceReader()
  scenario = finetune.excitation(loop.rate, seed, env.force_range)
  with standin.running(host, standin.Scenario(), reader.address) as robot:
    arm = FrankaArm(ArmConfig(address=host, force_source="standin"), force_reader=reader)
    with arm.impedance(np.full(3, 1500.0)) as session:
      out, _ = runtime.run_loop(arm, session,
                                lambda k, r: rng.uniform(env.stiffness_min, env.stiffness_max, 3),
                                lambda k: np.zeros(3), loop,
                                on_start=lambda t0: robot.episode(scenario, t0, steps * loop.period))
  reader.close()
  valid = out["valid"]
  return {f: out[f][valid] for f in buffer_lib.FIELDS}


def _finetuned(run: str):
  """(model state, robot transitions, finetune settings) of a fine-tuning run (without model/:
  its last round's checkpoint)."""
  ft_dir = pathlib.Path(run)
  ft_meta = json.loads((ft_dir / rundir.CONFIG_FILE).read_text())
  if (ft_dir / rundir.MODEL_DIR).exists():
    _, model, _ = rundir.load_model(ft_dir)
    return model, dict(np.load(ft_dir / "transitions.npz")), ft_meta.get("finetune")
  _, model, robot, rounds = finetune.last_round(ft_dir)  # a run still going (or stopped)
  print(f"{ft_dir} has no model/ yet: its checkpoint after round {rounds}")
  return model, robot, ft_meta.get("finetune")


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
  data = heldout_robot_data(meta, args.steps, args.seed, args.host)
  for i, (run, finetuned, robot, _) in enumerate(runs):
    name = "" if len(runs) == 1 else f": {run}"
    scratch, fit = ensemble.fit(ensemble.init(jax.random.PRNGKey(7)),
                                dataset_from_transitions(*(robot[f] for f in buffer_lib.FIELDS),
                                                         xp=np),
                                jax.random.PRNGKey(8))
    models += [(f"prior fine-tuned{name}", predict, finetuned),
               (f"from scratch{name}", predict, scratch)]
    print(f"{run}: fine-tuned on {len(robot['obs'])} robot transitions; scratch fit "
          f"{fit['epochs']} epochs")
  rows = [{"model": name, **score(fn, model, data)} for name, fn, model in models]
  print_table(rows, [("model", "model", "s"), ("mse_pos", "pos MSE m²", ".3e"),
                     ("mse_vel", "vel MSE (m/s)²", ".3e"), ("nll", "NLL", ".2f")])
  print(f"held-out: {len(data['obs'])} robot transitions")
  print(json.dumps({"experiment": "transfer", **device_info(), "prior": args.prior,
                    "other_priors": args.other_priors, "heldout": len(data["obs"]),
                    "finetuned": [{"run": run, "robot_transitions": len(robot["obs"]),
                                   "finetune": settings} for run, _, robot, settings in runs],
                    "rows": rows}))


if __name__ == "__main__":
  main()
