"""Transition buffer (ring semantics, validity) and orbax checkpoints (round trip, damage)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpvic_jax.data import buffer as buffer_lib
from mpvic_jax.data.checkpoint import Checkpointer, CheckpointError
from mpvic_jax.model.ensemble import EnsembleConfig, ProbabilisticEnsemble
from mpvic_jax.sim.env import EnvConfig, ImpedanceEnv, Physics, Transition


def make_transitions(start, shape, valid):
  """Transitions whose every field encodes its serial number (start, start + 1, ...)."""
  count = int(np.prod(shape))
  serial = (start + np.arange(count, dtype=np.float32)).reshape(*shape, 1)
  dims = {**buffer_lib.FIELDS, buffer_lib.PREV: 3}
  fields = {name: np.broadcast_to(serial + 0.1 * i, (*shape, dim)).copy()
            for i, (name, dim) in enumerate(dims.items())}
  return Transition(**fields, valid=np.asarray(valid, bool).reshape(shape),
                    saturation=np.zeros(shape, np.float32))


def test_append_keeps_valid_rows_and_wraps_around():
  append = jax.jit(buffer_lib.append)
  buf = buffer_lib.create(7)
  valid = np.array([[1, 0, 1], [1, 1, 0]], bool)  # (T=2, N=3): 4 valid
  buf = append(buf, make_transitions(0, (2, 3), valid))
  assert (int(buf.size), int(buf.cursor), int(buf.added), int(buf.rejected)) == (4, 4, 4, 2)
  np.testing.assert_array_equal(buf.obs[:4, 0], [0, 2, 3, 4])
  buf = append(buf, make_transitions(10, (2, 3), np.ones((2, 3))))  # 6 more: wraps, overwrites 3
  assert (int(buf.size), int(buf.cursor), int(buf.added), int(buf.rejected)) == (7, 3, 10, 2)
  np.testing.assert_array_equal(buf.obs[:, 0], [13, 14, 15, 4, 10, 11, 12])
  data = buffer_lib.to_dataset(buf)
  np.testing.assert_allclose(data.targets, 0.4 - 0.0, atol=1e-6)  # next_obs - obs = 0.4 (field 4)
  np.testing.assert_allclose(data.inputs[:, 6:9], buf.stiffness + 0.0)
  with pytest.raises(ValueError, match="capacity 7"):
    buffer_lib.append(buf, make_transitions(0, (8,), np.ones(8)))
  with pytest.raises(ValueError, match="empty"):
    buffer_lib.to_dataset(buffer_lib.create(3))
  with pytest.raises(ValueError, match="capacity"):
    buffer_lib.create(0)


def test_a_buffer_for_a_k_prev_model_keeps_it_as_the_last_three_inputs():
  """``create(prev_stiffness=True)`` keeps each transition's K_prev (field 5, +0.5) and the
  dataset's inputs end with it (18); a plain buffer keeps none (15 inputs, no leaf for it)."""
  transitions = make_transitions(0, (2, 3), np.ones((2, 3)))
  buf = jax.jit(buffer_lib.append)(buffer_lib.create(8, prev_stiffness=True), transitions)
  data = buffer_lib.to_dataset(buf)
  assert data.inputs.shape == (6, 18)
  np.testing.assert_allclose(data.inputs[:, 15:], np.arange(6)[:, None] + 0.5 + np.zeros(3),
                             atol=1e-6)
  plain = buffer_lib.create(8)
  assert plain.prev_stiffness is None and len(jax.tree.leaves(plain)) == 9
  assert buffer_lib.to_dataset(buffer_lib.append(plain, transitions)).inputs.shape == (6, 15)


@pytest.fixture
def run_state():
  ensemble = ProbabilisticEnsemble(EnsembleConfig(num_members=2, hidden_sizes=(8, 8)))
  buf = buffer_lib.append(buffer_lib.create(16), make_transitions(0, (4, 2), np.ones((4, 2))))
  return {"model": ensemble.init(jax.random.PRNGKey(0)), "buffer": buf,
          "round": jnp.int32(3), "key": jax.random.PRNGKey(5)}


def zeros_like(tree):
  return jax.tree.map(jnp.zeros_like, tree)


def test_checkpoint_round_trip_is_exact_and_keeps_last_k(tmp_path, run_state):
  ckpt = Checkpointer(tmp_path / "ckpt", max_to_keep=2)
  for step in range(4):
    ckpt.save(step, jax.tree.map(lambda a: a + step if a.dtype.kind == "f" else a, run_state),
              {"round": step, "name": "test"})
  assert ckpt.steps() == [2, 3]
  restored, config = ckpt.restore(zeros_like(run_state))
  assert config == {"round": 3, "name": "test"}
  expected = jax.tree.map(lambda a: a + 3 if a.dtype.kind == "f" else a, run_state)
  assert jax.tree.structure(restored) == jax.tree.structure(expected)
  for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(expected)):
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)
  older, config = ckpt.restore(zeros_like(run_state), step=2)
  assert config["round"] == 2
  ckpt.close()


def test_checkpoint_round_trips_an_mjx_env_state(tmp_path):
  """A batched MJX env state has zero-size arrays (no actuator state: ``act`` is (N, 0)), which
  orbax alone refuses to save; the explore job checkpoints exactly this state on a GPU."""
  env = ImpedanceEnv(EnvConfig(num_envs=2, physics=Physics(backend="mjx")))
  state = jax.jit(env.reset_batch)(jax.random.PRNGKey(3))
  assert any(np.size(leaf) == 0 for leaf in jax.tree.leaves(state))
  with Checkpointer(tmp_path / "ckpt") as ckpt:
    ckpt.save(0, state, {})
    restored, _ = ckpt.restore(zeros_like(state))
  assert jax.tree.structure(restored) == jax.tree.structure(state)
  for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
    assert got.shape == want.shape and got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)


def largest_file(folder: pathlib.Path) -> pathlib.Path:
  return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_damaged_latest_checkpoint_reported_and_older_usable(tmp_path, run_state, damage):
  ckpt = Checkpointer(tmp_path / "ckpt", max_to_keep=3)
  ckpt.save(1, run_state, {"round": 1})
  ckpt.save(2, run_state, {"round": 2})
  victim = largest_file(tmp_path / "ckpt" / "2" / "state")
  raw = bytearray(victim.read_bytes())
  if damage == "truncate":
    victim.write_bytes(bytes(raw[: len(raw) // 2]))
  else:
    raw[len(raw) // 2] ^= 0xFF
    victim.write_bytes(bytes(raw))
  with pytest.raises(CheckpointError, match=r"step 2 .*other saved steps \[1\]"):
    ckpt.restore(zeros_like(run_state))
  restored, config = ckpt.restore(zeros_like(run_state), step=1)
  assert config == {"round": 1}
  for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(run_state)):
    np.testing.assert_array_equal(got, want)
  with pytest.raises(CheckpointError, match="no checkpoint step 7"):
    ckpt.restore(run_state, step=7)
  ckpt.close()


def test_empty_checkpoint_directory_reported(tmp_path, run_state):
  with pytest.raises(CheckpointError, match="no checkpoints"):
    Checkpointer(tmp_path / "none").restore(run_state)
