"""The ideal impedance behaviour in closed form: a known model to test learning and planning
against.

Per axis, the VIC of eq. (3) with M = 1 kg and D = 2 sqrt(K) makes the TCP a critically damped
mass-spring-damper about the target: ``xdd = -K (x - x_r) - 2 sqrt(K) xd + force``. Over a step dt
with K, force and x_r held, the exact solution with ``w = sqrt(K)``, ``e = x - x_r`` is

  [e', v'] = exp(-w dt) [[1 + w dt, dt], [-w² dt, 1 - w dt]] [e, v]
             + force [(1 - exp(-w dt)(1 + w dt)) / w², dt exp(-w dt)]

(the first forcing term tends to dt²/2 as K -> 0, a free mass). ``ideal_impedance_step`` applies it
to the model's state s = [x (3), xd (3)], so it has the learnt model's signature and can stand in
for it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def ideal_impedance_step(obs, stiffness, force, target, dt: float = 0.1, mass: float = 1.0):
  """Next state of the ideal impedance (all arrays broadcast; last axis 6 or 3).

  Args:
    obs: (..., 6) position (m) and velocity (m/s).
    stiffness: (..., 3) N/m, >= 0.
    force: (..., 3) N, environment on the TCP.
    target: (..., 3) m.
    dt: step, s.
    mass: apparent mass M, kg (D = 2 sqrt(K M) keeps the critical damping).
  Returns:
    (..., 6) next position and velocity.
  """
  pos, vel = obs[..., :3], obs[..., 3:]
  w = jnp.sqrt(jnp.maximum(stiffness, 0.0) / mass)
  a = force / mass
  wt = w * dt
  decay = jnp.exp(-wt)
  e = pos - target
  small = wt < 1e-2
  w_safe = jnp.where(small, 1.0, w)
  # (1 - e^{-wt}(1 + wt)) / w^2, by its series where wt is small (cancellation)
  forced_pos = jnp.where(small, dt ** 2 * (0.5 - wt / 3.0 + wt ** 2 / 8.0),
                         (1.0 - decay * (1.0 + wt)) / w_safe ** 2)
  e_next = decay * ((1.0 + wt) * e + dt * vel) + a * forced_pos
  v_next = decay * (-w ** 2 * dt * e + (1.0 - wt) * vel) + a * dt * decay
  return jnp.concatenate([e_next + target, v_next], axis=-1)


def random_inputs(key, n: int, stiffness_range=(0.0, 3000.0), scale: float = 1.0):
  """n random model inputs like the paper's excitation: obs (position ±0.1 m, velocity ±0.3 m/s),
  stiffness U[stiffness_range] N/m, force ±20 N, target ±0.1 m; ``scale`` widens all but K.
  Returns (obs (n, 6), stiffness (n, 3), force (n, 3), target (n, 3)), float32."""
  keys = jax.random.split(key, 4)
  u = lambda k, shape, bound: jax.random.uniform(k, shape, minval=-bound, maxval=bound) * scale
  obs = jnp.concatenate([u(keys[0], (n, 3), 0.1), u(jax.random.fold_in(keys[0], 1), (n, 3), 0.3)],
                        1)
  stiffness = jax.random.uniform(keys[1], (n, 3), minval=stiffness_range[0],
                                 maxval=stiffness_range[1])
  return obs, stiffness, u(keys[2], (n, 3), 20.0), u(keys[3], (n, 3), 0.1)


def noisy_transitions(key, n: int, noise_std, stiffness_range=(0.0, 3000.0), dt: float = 0.1):
  """(obs, stiffness, force, target, next_obs) of the ideal impedance with Gaussian noise of
  standard deviation ``noise_std`` ((6,) or scalar; m, m/s) added to next_obs."""
  key_in, key_noise = jax.random.split(key)
  obs, stiffness, force, target = random_inputs(key_in, n, stiffness_range)
  next_obs = ideal_impedance_step(obs, stiffness, force, target, dt)
  next_obs = next_obs + jnp.asarray(noise_std, jnp.float32) * jax.random.normal(key_noise, (n, 6))
  return obs, stiffness, force, target, next_obs


class IdealImpedanceModel:
  """``ideal_impedance_step`` with the interface of ``ProbabilisticEnsemble`` (for the planner).

  ``num_members`` identical members predict the exact Δs with variance ``noise_std²`` (default
  0: deterministic). ``predict``'s first argument (model parameters) is ignored.
  """

  def __init__(self, dt: float = 0.1, noise_std=0.0, num_members: int = 1):
    self.dt, self.noise_std, self.num_members = dt, noise_std, num_members

  def predict(self, params, x, per_member: bool = False):
    """x (..., 15) -> mean, var (B, ..., 6); with per_member, x is (B, n, 15)."""
    del params
    x = jnp.asarray(x, jnp.float32)
    obs, stiffness, force, target = x[..., :6], x[..., 6:9], x[..., 9:12], x[..., 12:15]
    delta = ideal_impedance_step(obs, stiffness, force, target, self.dt) - obs
    var = jnp.broadcast_to(jnp.asarray(self.noise_std, jnp.float32) ** 2, delta.shape)
    if not per_member:
      shape = (self.num_members, *delta.shape)
      delta, var = jnp.broadcast_to(delta, shape), jnp.broadcast_to(var, shape)
    return delta, var
