"""Physics backends behind one interface: MJX (any JAX device) and MuJoCo's C engine (CPU).

Both expose pure, jittable, vmappable functions of one robot's physics state:
  init(qpos, qvel) -> phys            a fresh state at rest configuration qpos, velocity qvel
  sense(phys, mass) -> ArmState       what the VIC needs at the current state
  advance(phys, ctrl, qfrc, mass, joints) -> phys
                                      ``substeps`` physics steps with ctrl (nu,) and
                                      qfrc_applied (nv,) held constant
  qpos(phys), qvel(phys)              (nq,), (nv,)

``mass`` (k,) kg is this robot's mass of each body in ``mass_bodies`` (the body ids given at
construction; k = 0, ``None`` or the model's own masses when nothing is randomised), so one batch
can hold e.g. a cube of a different mass per trial. ``joints`` (``Joints``, backends built with
``joint_params=True``; ``None``: the model's own) is this robot's arm-joint damping, friction and
actuation delay.

MJX is the default on accelerators. On the CPU, batched MJX runs far below MuJoCo's C engine (see
docs/journal/speed.md, "CPU speed"), so ``backend="auto"`` picks the C engine there: its
``advance`` calls
``mujoco.rollout`` on all cores and ``sense`` calls mj_fwdPosition / mj_fwdVelocity / mj_fullM /
mj_jacSite, both through ``jax.pure_callback`` so the env stays one jitted function.
"""

from __future__ import annotations

import contextlib
import copy
import io
import os
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np

from mpvic_jax import platform as platform_lib
from mpvic_jax.sim import robot
from mpvic_jax.sim.controller import ArmState

# MJX prints "Failed to import warp" lines when its optional Warp backend is not installed:
# import it with those lines dropped (anything else it prints still shows).
with contextlib.redirect_stdout(io.StringIO()) as _printed:
  from mujoco import mjx  # pylint: disable=g-import-not-at-top
sys.stdout.write("".join(line for line in _printed.getvalue().splitlines(True)
                         if "import warp" not in line and "import mujoco_warp" not in line))

# The constraint rows a wrist-force estimate reads: contacts and equality constraints. Left out:
# the joints' dry friction (``frictionloss`` is a constraint in MuJoCo) and limits, which a
# Franka's link-side torque sensors do not see as an external force.
_SENSED_ROWS = np.array([int(mujoco.mjtConstraint.mjCNSTR_EQUALITY),
                         int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
                         int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
                         int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC)])


def sensed_constraint_torque(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
  """(nv,) N m, after ``mj_forward``: the part of ``qfrc_constraint`` from the rows in
  ``_SENSED_ROWS`` (``qfrc_constraint`` less its friction-loss and limit rows; exactly
  ``qfrc_constraint`` where no such row is active)."""
  other = ~np.isin(data.efc_type, _SENSED_ROWS)
  if not other.any():
    return data.qfrc_constraint.copy()
  left_out = np.zeros(model.nv)
  mujoco.mj_mulJacTVec(model, data, left_out, np.where(other, data.efc_force, 0.0))
  return data.qfrc_constraint - left_out


def _sensed_constraint_torque_mjx(data: mjx.Data) -> jax.Array:
  """MJX's ``sensed_constraint_torque`` (its rows padded to a fixed count carry no force)."""
  impl = data._impl  # pylint: disable=protected-access  (MJX's home of the efc_* fields)
  other = ~jnp.isin(impl.efc_type, jnp.asarray(_SENSED_ROWS))
  left_out = jnp.matmul(impl.efc_J.T, jnp.where(other, impl.efc_force, 0.0),
                        precision=jax.lax.Precision.HIGHEST)
  return data.qfrc_constraint - left_out


BACKENDS = ("auto", "mjx", "c")


class Joints(NamedTuple):
  """One robot's own arm-joint dynamics (domain randomisation).

  Attributes:
    damping: (7,) viscous joint damping, N m s / rad (MuJoCo's ``dof_damping``).
    friction: (7,) dry joint friction, N m (MuJoCo's ``dof_frictionloss``).
    delay: () int32, physics steps (0 to ``substeps``) each new ctrl waits before it acts.
    prev_ctrl: (nu,) the ctrl that acts meanwhile (the last update's).
  """
  damping: jax.Array
  friction: jax.Array
  delay: jax.Array
  prev_ctrl: jax.Array


def _sensed_fields(n: int, push: bool = False):
  """(name, shape) of the ArmState fields the C engine's sense callback returns."""
  return ((("q", (n,)), ("qd", (n,)), ("mass_matrix", (n, n)), ("jacobian", (6, n)),
           ("bias", (n,)), ("tcp_pos", (3,)), ("tcp_rot", (3, 3)))
          + ((("push_jacobian", (3, n)),) if push else ()))


def check_backend(name: str, field: str = "backend") -> None:
  """``name`` must be one of ``BACKENDS`` (checked without starting JAX's backends; the error
  names ``field``)."""
  if name not in BACKENDS:
    raise ValueError(f"{field}={name!r} is unknown; allowed: {list(BACKENDS)}")


def resolve_backend(name: str, platform: str | None = None) -> str:
  """'auto' -> 'c' on a CPU ``platform`` (None: JAX's default backend), 'mjx' otherwise."""
  check_backend(name)
  if name == "auto":
    return "c" if platform_lib.is_cpu(platform) else "mjx"
  return name


def make_physics(model: mujoco.MjModel, backend: str, substeps: int,
                 sense_constraints: bool = False, mass_bodies: tuple[int, ...] = (),
                 joint_params: bool = False, push_body: int | None = None):
  """The backend's physics. ``sense_constraints``: the C engine also reports the arm's
  constraint torques (``ArmState.tau_constraint``; MJX always does). ``mass_bodies``: ids of the
  bodies whose mass each robot sets (the ``mass`` argument of ``sense`` / ``advance``).
  ``joint_params``: each robot sets its arm joints' damping, friction and delay (``Joints``).
  ``push_body``: ``sense`` also reports the Jacobian of this body's centre of mass
  (``ArmState.push_jacobian``)."""
  backend = resolve_backend(backend)
  if backend == "mjx":
    return MjxPhysics(model, substeps, mass_bodies, joint_params, push_body)
  return CPhysics(model, substeps, sense_constraints=sense_constraints, mass_bodies=mass_bodies,
                  joint_params=joint_params, push_body=push_body)


def _check_mass_bodies(model: mujoco.MjModel, mass_bodies: tuple[int, ...]) -> tuple[int, ...]:
  bodies = tuple(int(b) for b in mass_bodies)
  if any(not 0 < b < model.nbody for b in bodies) or len(set(bodies)) != len(bodies):
    raise ValueError(f"mass_bodies={bodies} must be distinct body ids in [1, {model.nbody - 1}]")
  return bodies


class MjxPhysics:
  """MJX backend: the state is an ``mjx.Data``.

  Without per-robot masses the state's position and velocity stages (kinematics, mass matrix,
  bias forces, constraint Jacobian) are kept current for its qpos/qvel: ``init`` and ``advance``
  end by computing them, ``sense`` only reads them, and the first physics step of ``advance``
  starts from them instead of recomputing. That is one forward position/velocity pass fewer per
  VIC update (1 in 6 of the ones an update runs); with ``mass_bodies`` or ``joint_params``
  (parameters set per call, so a state may have been computed with others) every call
  recomputes, as ``mjx.step`` does.

  MJX sizes its constraint rows from the model: with ``joint_params`` the arm's joints get
  friction rows (their friction set per call), so the model put on the device has a placeholder
  friction there.
  """

  name = "mjx"

  def __init__(self, model: mujoco.MjModel, substeps: int, mass_bodies: tuple[int, ...] = (),
               joint_params: bool = False, push_body: int | None = None):
    self.mj_model = model
    self.joint_params = joint_params
    self.push_body = push_body
    if joint_params:
      model = copy.copy(model)
      model.dof_frictionloss[:robot.N_JOINTS] = 1.0  # rows for every arm joint; set per call
    self.model = mjx.put_model(model)
    self.substeps = substeps
    self.mass_bodies = _check_mass_bodies(model, mass_bodies)
    self._mass_ids = jnp.asarray(self.mass_bodies, jnp.int32)
    self._tcp_site = model.site(robot.TCP_SITE).id
    self._tcp_body = int(model.site_bodyid[self._tcp_site])
    self._template = mjx.make_data(model)
    self.stages_current = (not self.mass_bodies and not joint_params
                           and model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER)

  def init(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
    data = self._template.replace(qpos=jnp.asarray(qpos, jnp.float32),
                                  qvel=jnp.asarray(qvel, jnp.float32))
    return _position_velocity(self.model, data) if self.stages_current else data

  def _model(self, mass: jax.Array | None, joints: Joints | None = None) -> mjx.Model:
    """The model with this robot's body masses and joints (a batched model under vmap);
    ``joints`` None: the model's own (what ``sense`` uses: kinematics need no joint damping)."""
    model = self.model
    if mass is not None and self.mass_bodies:
      model = model.replace(
          body_mass=model.body_mass.at[self._mass_ids].set(jnp.asarray(mass, jnp.float32)))
    if self.joint_params and joints is not None:
      n = robot.N_JOINTS
      model = model.replace(
          dof_damping=model.dof_damping.at[:n].set(jnp.asarray(joints.damping, jnp.float32)),
          dof_frictionloss=model.dof_frictionloss.at[:n].set(
              jnp.asarray(joints.friction, jnp.float32)))
    return model

  def sense(self, data: mjx.Data, mass: jax.Array | None = None) -> ArmState:
    model = self._model(mass)
    if not self.stages_current:
      data = _position_velocity(model, data)
    n = robot.N_JOINTS
    jacp, jacr = mjx.jac(model, data, data.site_xpos[self._tcp_site], self._tcp_body)
    push = None
    if self.push_body is not None:
      push = mjx.jac(model, data, data.xipos[self.push_body], self.push_body)[0].T[:, :n]
    return ArmState(
        q=data.qpos[:n], qd=data.qvel[:n],
        mass_matrix=mjx.full_m(model, data)[:n, :n],
        jacobian=jnp.concatenate([jacp.T, jacr.T])[:, :n],
        bias=data.qfrc_bias[:n],
        tcp_pos=data.site_xpos[self._tcp_site],
        tcp_rot=data.site_xmat[self._tcp_site].reshape(3, 3),
        tau_constraint=_sensed_constraint_torque_mjx(data)[:n], push_jacobian=push)

  def advance(self, data: mjx.Data, ctrl: jax.Array, qfrc: jax.Array,
              mass: jax.Array | None = None, joints: Joints | None = None) -> mjx.Data:
    model = self._model(mass, joints)
    data = data.replace(ctrl=ctrl, qfrc_applied=qfrc)
    if not self.stages_current:
      if self.joint_params and joints is not None:  # the last ctrl acts for ``delay`` steps
        def step(i, d):
          return mjx.step(model, d.replace(ctrl=jnp.where(i < joints.delay, joints.prev_ctrl,
                                                          ctrl)))
        return jax.lax.fori_loop(0, self.substeps, step, data)
      return jax.lax.fori_loop(0, self.substeps, lambda _, d: mjx.step(model, d), data)
    data = _euler_step_from_velocity_stage(model, data)
    data = jax.lax.fori_loop(1, self.substeps, lambda _, d: mjx.step(model, d), data)
    return _position_velocity(model, data)

  @staticmethod
  def qpos(data: mjx.Data) -> jax.Array:
    return data.qpos

  @staticmethod
  def qvel(data: mjx.Data) -> jax.Array:
    return data.qvel


def _position_velocity(model: mjx.Model, data: mjx.Data) -> mjx.Data:
  """MJX's forward position and velocity stages (sensors are disabled, see ``robot``)."""
  return mjx.fwd_velocity(model, mjx.fwd_position(model, data))


def _euler_step_from_velocity_stage(model: mjx.Model, data: mjx.Data) -> mjx.Data:
  """``mjx.step`` (Euler) for data whose position and velocity stages are current: the rest of
  ``mjx.forward`` (actuation, acceleration, constraint solve) and the integration."""
  data = mjx.fwd_acceleration(model, mjx.fwd_actuation(model, data))
  # As mjx.forward: no constraint rows (a scene without limits or contacts) -> no solve.
  if data._impl.efc_J.size == 0:  # pylint: disable=protected-access
    data = data.replace(qacc=data.qacc_smooth)
  else:
    data = mjx.solve(model, data)
  return mjx.euler(model, data)


class CState(NamedTuple):
  """C-engine state of one robot: MuJoCo's mjSTATE_FULLPHYSICS vector (nstate,), float32, and
  the arm's constraint torques (7,) N m after the last ``advance`` (zeros unless the backend
  senses them).

  Its time entry is restarted at every ``advance`` (time does not enter the dynamics); use the
  env's step counter for time.
  """
  state: jax.Array
  tau_constraint: jax.Array


_FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
_CONTROL_SPEC = mujoco.mjtState.mjSTATE_CTRL.value | mujoco.mjtState.mjSTATE_QFRC_APPLIED.value


class CPhysics:
  """MuJoCo C-engine backend (CPU only), called from JAX through ``pure_callback``."""

  name = "c"

  def __init__(self, model: mujoco.MjModel, substeps: int, num_threads: int | None = None,
               sense_constraints: bool = False, mass_bodies: tuple[int, ...] = (),
               joint_params: bool = False, push_body: int | None = None):
    self.mj_model = model
    self.push_body = push_body
    self.substeps = substeps
    self.mass_bodies = _check_mass_bodies(model, mass_bodies)
    self.joint_params = joint_params
    self._mass_ids = np.asarray(self.mass_bodies, np.int64)
    self._robot_models: list[mujoco.MjModel] = []  # per-robot copies when parameters vary
    # One extra mj_forward per robot and VIC update (single-threaded): only where asked.
    self.sense_constraints = sense_constraints
    self.nstate = mujoco.mj_stateSize(model, _FULLPHYSICS)
    self._tcp_site = model.site(robot.TCP_SITE).id
    self._num_threads = num_threads or os.cpu_count() or 1
    self._datas = [mujoco.MjData(model) for _ in range(self._num_threads)]
    self._sense_data = mujoco.MjData(model)
    self._roller = mujoco.rollout.Rollout(nthread=self._num_threads)
    data = mujoco.MjData(model)
    self._qpos_slice = slice(1, 1 + model.nq)  # FULLPHYSICS = [time, qpos, qvel, act, ...]
    self._qvel_slice = slice(1 + model.nq, 1 + model.nq + model.nv)
    template = np.empty(self.nstate)
    mujoco.mj_getState(model, data, template, _FULLPHYSICS)
    self._template = template

  # --- pure functions ---------------------------------------------------------------------------
  def init(self, qpos: jax.Array, qvel: jax.Array) -> CState:
    state = jnp.asarray(self._template, jnp.float32)
    state = state.at[self._qpos_slice].set(qpos).at[self._qvel_slice].set(qvel)
    return CState(state, jnp.zeros(robot.N_JOINTS, jnp.float32))

  def qpos(self, phys: CState) -> jax.Array:
    return phys.state[..., self._qpos_slice]

  def qvel(self, phys: CState) -> jax.Array:
    return phys.state[..., self._qvel_slice]

  def _mass_arg(self, phys: CState, mass: jax.Array | None) -> jax.Array:
    """(..., k) masses aligned with the batch of ``phys`` (the model's own when ``None``)."""
    if mass is None:
      mass = jnp.asarray(self.mj_model.body_mass[self._mass_ids], jnp.float32)
    return jnp.broadcast_to(jnp.asarray(mass, jnp.float32),
                            phys.state.shape[:-1] + (len(self.mass_bodies),))

  def sense(self, phys: CState, mass: jax.Array | None = None) -> ArmState:
    n = robot.N_JOINTS
    batch = phys.state.shape[:-1]
    out_shapes = {k: jax.ShapeDtypeStruct(batch + s, jnp.float32)
                  for k, s in _sensed_fields(n, self.push_body is not None)}
    sensed = jax.pure_callback(self._sense_host, out_shapes, phys.state,
                               self._mass_arg(phys, mass), vmap_method="broadcast_all")
    return ArmState(**sensed, tau_constraint=phys.tau_constraint)

  def advance(self, phys: CState, ctrl: jax.Array, qfrc: jax.Array,
              mass: jax.Array | None = None, joints: Joints | None = None) -> CState:
    batch = phys.state.shape[:-1]
    out = jax.ShapeDtypeStruct(batch + (self.nstate + robot.N_JOINTS,), jnp.float32)
    args = [phys.state, ctrl, qfrc, self._mass_arg(phys, mass)]
    if self.joint_params:
      if joints is None:
        n, m = robot.N_JOINTS, self.mj_model
        joints = Joints(m.dof_damping[:n], m.dof_frictionloss[:n], 0, ctrl)
      args += [jnp.broadcast_to(jnp.asarray(v, jnp.float32), batch + jnp.shape(v))
               for v in joints]
    packed = jax.pure_callback(self._advance_host, out, *args, vmap_method="broadcast_all")
    return CState(packed[..., :self.nstate], packed[..., self.nstate:])

  # --- host side --------------------------------------------------------------------------------
  def _models_for(self, masses: np.ndarray, damping: np.ndarray | None = None,
                  friction: np.ndarray | None = None) -> list[mujoco.MjModel]:
    """One model per robot of the flat batch (masses (count, k); damping and friction
    (count, 7), ``None``: as last set), or the shared one."""
    if not self.mass_bodies and not self.joint_params:
      return [self.mj_model]
    while len(self._robot_models) < len(masses):
      self._robot_models.append(copy.copy(self.mj_model))
    models = self._robot_models[:len(masses)]
    n = robot.N_JOINTS
    for i, model in enumerate(models):
      model.body_mass[self._mass_ids] = masses[i]
      if damping is not None:
        model.dof_damping[:n] = damping[i]
        model.dof_frictionloss[:n] = friction[i]
    return models

  def _sense_host(self, states: np.ndarray, masses: np.ndarray) -> dict[str, np.ndarray]:
    batch = states.shape[:-1]
    flat = np.asarray(states, np.float64).reshape(-1, self.nstate)
    d, n = self._sense_data, robot.N_JOINTS
    count = flat.shape[0]
    models = self._models_for(np.asarray(masses, np.float64).reshape(count, -1))
    push = self.push_body is not None
    out = {k: np.empty((count,) + s, np.float32) for k, s in _sensed_fields(n, push)}
    full_m = np.empty((self.mj_model.nv, self.mj_model.nv))
    jac = np.empty((6, self.mj_model.nv))
    for i in range(count):
      m = models[i % len(models)]
      mujoco.mj_setState(m, d, flat[i], _FULLPHYSICS)
      mujoco.mj_fwdPosition(m, d)
      mujoco.mj_fwdVelocity(m, d)
      mujoco.mj_fullM(m, d, full_m)
      mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self._tcp_site)
      out["q"][i] = d.qpos[:n]
      out["qd"][i] = d.qvel[:n]
      out["mass_matrix"][i] = full_m[:n, :n]
      out["jacobian"][i] = jac[:, :n]
      out["bias"][i] = d.qfrc_bias[:n]
      out["tcp_pos"][i] = d.site_xpos[self._tcp_site]
      out["tcp_rot"][i] = d.site_xmat[self._tcp_site].reshape(3, 3)
      if push:
        mujoco.mj_jacBodyCom(m, d, jac[:3], None, self.push_body)
        out["push_jacobian"][i] = jac[:3, :n]
    return {k: v.reshape(batch + v.shape[1:]) for k, v in out.items()}

  def _advance_host(self, states: np.ndarray, ctrl: np.ndarray, qfrc: np.ndarray,
                    masses: np.ndarray, *joints: np.ndarray) -> np.ndarray:
    batch = states.shape[:-1]
    m = self.mj_model
    flat = np.asarray(states, np.float64).reshape(-1, self.nstate)
    count = len(flat)
    damping, friction, delay, prev = (
        [np.asarray(v, np.float64).reshape(count, -1) for v in joints] or [None] * 4)
    models = self._models_for(np.asarray(masses, np.float64).reshape(count, -1), damping,
                              friction)
    control = np.concatenate([np.asarray(ctrl, np.float64).reshape(-1, m.nu),
                              np.asarray(qfrc, np.float64).reshape(-1, m.nv)], axis=-1)
    control = np.repeat(control[:, None, :], self.substeps, axis=1)
    if delay is not None:  # the last ctrl acts for each robot's first ``delay`` steps
      waiting = np.arange(self.substeps)[None, :] < np.rint(delay)
      control[..., :m.nu] = np.where(waiting[..., None], prev[:, None, :], control[..., :m.nu])
    bad_input = ~(np.isfinite(flat).all(axis=1) & np.isfinite(control[:, 0]).all(axis=1))
    flat[bad_input] = self._template  # simulate something harmless; the result is NaN below
    control[bad_input] = 0.0
    flat[:, 0] = 0.0  # time does not enter the dynamics; restarting it keeps float32 exact
    traj, _ = self._roller.rollout(models, self._datas, flat, control,
                                   control_spec=_CONTROL_SPEC, nstep=self.substeps)
    out = traj[:, -1, :]
    # MuJoCo resets a diverged mjData to qpos0 with a warning (time restarts at 0). Turn that and
    # non-finite input into NaN, so the env's divergence check sees it instead of a silent reset.
    diverged = bad_input | (out[:, 0] < (self.substeps - 0.5) * m.opt.timestep)
    out[diverged] = np.nan
    tau = np.zeros((len(out), robot.N_JOINTS))
    if self.sense_constraints:  # the constraint torques at the end state under the held input
      d = self._sense_data
      for i in np.flatnonzero(~diverged):
        model = models[i % len(models)]
        mujoco.mj_setState(model, d, out[i], _FULLPHYSICS)
        d.ctrl[:], d.qfrc_applied[:] = control[i, -1, :m.nu], control[i, -1, m.nu:]
        mujoco.mj_forward(model, d)
        tau[i] = sensed_constraint_torque(model, d)[:robot.N_JOINTS]
    packed = np.concatenate([out, tau], axis=1).astype(np.float32)
    return packed.reshape(batch + (self.nstate + robot.N_JOINTS,))

