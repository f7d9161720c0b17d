"""The StableMimic G1 environment: pure-functional MJX, one env per call, vmapped by callers.

The robot is a `robots.RobotSpec` (default the config's ``env.robot``, `robots.get_robot`), the observation an `obs.ObsLayout`
(`obs.make_layout(robot, config.history)`), the physics `physics` (MJX, `EnvConfig.physics_impl`).

Step order (`step`, one named phase each, as mjlab documents its step order):
  1. physics       push; assist force (`assist_share`); action -> joint targets (default + scale * a)
                   -> n MJX substeps -> kinematics
  2. references    live command and hidden get-up reference advance one frame
  3. terms         Gaussian-kernel terms and pose similarities on the successor state
  4. regimes       regime switches (tracking / recovery / transition) and terminations
  5. rewards       the named-term table of `rewards.py` for the regime the action was taken in
  6. observations  gate target, actor / critic history, info
  7. reset         auto-reset of ended episodes (inside jit)

Regimes (the paper's names):
  TRACKING    reward lambda_cmd * K_cmd; BeyondMimic terminations.
  RECOVERY    reward lambda_get * K_get on the hidden get-up reference (root height only for
              position); the command term is zero. Target error persisting 2.0 s terminates.
              Terminal similarity to the get-up's last frame starts the transition.
              Optional assist curriculum (HoST's pulling force, `RegimeConfig.assist_weight`):
              an upward force at the torso of a down start, each env's level falling with its
              successes and rising with its time-outs.
  TRANSITION  1.5 s; reward alpha_t * lambda_trans * K_cmd, the command first re-aligned
              horizontally to the recovered pose (command yaw and local motion kept).

Everything the actor sees is deployable (no reference, no regime); the gate target, the hidden
get-up reference and the critic features are training-only privileged signals.

The pure pieces it is built from (shared with the plain-MuJoCo evaluator and render): `kernels`
(the Gaussian kernel K), `features` (robot view, observation features), `randomization` (reset
perturbation, domain randomization), `rewards` (the reward table).
"""

from __future__ import annotations

import copy
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from stablemimic_jax.robots import get_robot
from stablemimic_jax.envs import obs as O
from stablemimic_jax.sim import physics as P
from stablemimic_jax.envs import rewards as R
from stablemimic_jax.envs import terminations as T
from stablemimic_jax.config import EnvConfig
from stablemimic_jax.envs.features import lowest_geom_z, robot_geom_extent, robot_view
from stablemimic_jax.envs.kernels import KERNEL_TERMS, SIMILARITY_FAMILIES, pose_similarity, tracking_kernel
from stablemimic_jax.motion.library import MotionLibrary, ReferenceFrame
from stablemimic_jax.envs.regimes import RECOVERY, REGIME_NAMES, TRACKING, TRANSITION  # noqa: F401  (re-exported)
from stablemimic_jax.sim.physics import mjx  # imported quietly (no "Failed to import warp" without physics_impl=warp)
from stablemimic_jax.envs.randomization import Randomization, perturbed_qpos_qvel, randomized_model, sample_randomization
from stablemimic_jax.robots.spec import RobotSpec
from stablemimic_jax.envs.sampler import BinTable, SamplerState, bin_probabilities, last_frames, sample_frame
from stablemimic_jax.envs.terminations import TERMINATION_CAUSES  # noqa: F401  (re-exported)

# Why an episode ended (counted per rollout by the trainer): `terminations.TERMINATION_CAUSES`.

# Observation layout of the G1 with the default history (the env's own is `G1Env.layout`):
# per history frame [command | get-up slots | proprio], oldest frame first; see `obs.py`.
LAYOUT = O.LAYOUT
COMMAND_DIM = LAYOUT.group_size("command")  # ref joint pos J, ref joint vel J, ref anchor orientation 6D
GETUP_DIM = LAYOUT.group_size("getup")      # same layout for the get-up reference; always zero for the actor
PROPRIO_DIM = LAYOUT.group_size("proprio")  # ang vel 3, projected gravity 3, joint pos J, joint vel J, last action J
FRAME_DIM = LAYOUT.frame_size               # 221 for the G1
CRITIC_DIM = LAYOUT.critic_size             # 1428 for the G1


def gate_target_of(regime, alpha, recovered_like):
    """Gate target y_t = (w_motion, w_recovery): tracking (1,0), recovery (0,1), transition
    linear in alpha; a recovered-like reset keeps (1,0)."""
    rec = jnp.where(regime == TRACKING, 0.0, jnp.where(regime == RECOVERY, 1.0, 1.0 - alpha))
    rec = jnp.where(recovered_like, 0.0, rec)
    return jnp.stack([1.0 - rec, rec]).astype(jnp.float32)


@struct.dataclass
class State:
    data: mjx.Data
    actor_hist: jax.Array    # (H, frame) corrupted actor frames, get-up slots zero
    critic_hist: jax.Array   # (H, frame) clean frames with the get-up reference filled in
    critic_obs: jax.Array    # (critic,)
    regime: jax.Array        # () int32
    cmd_clip: jax.Array
    cmd_frame: jax.Array
    get_clip: jax.Array
    get_frame: jax.Array
    align_xy: jax.Array      # (2,) horizontal re-alignment of the command
    steps: jax.Array         # () int32 control steps in this episode
    err_steps: jax.Array     # () int32 consecutive steps with recovery target error
    trans_steps: jax.Array   # () int32 steps into the transition
    recovered_like: jax.Array  # () bool recovery reset already near the command height
    last_action: jax.Array   # (J,)
    push_countdown: jax.Array  # () int32
    rand: Randomization
    start_library: jax.Array  # () int32 0: command (tracking reset), 1: get-up (recovery reset)
    assist: jax.Array        # () this env's assist-curriculum level in [0, 1], kept across resets (0: off)
    ep_return: jax.Array
    ep_track: jax.Array      # () normalized tracking kernel K_cmd / sum(w) summed over the tracking-regime steps
    ep_budget: jax.Array     # () int32 steps this episode could last (horizon, or the command's frames left)
    rng: jax.Array
    reward: jax.Array
    done: jax.Array          # () float32: episode ended (failure or time-out) this step
    truncation: jax.Array    # () float32: ended by time-out / command end (bootstrap)
    info: dict[str, Any]

    @property
    def obs(self) -> jax.Array:
        """The actor observation (history flattened oldest first, 884 for the G1); works batched too."""
        return self.actor_hist.reshape(self.actor_hist.shape[:-2] + (-1,))


class G1Env:
    """Pure-functional G1 environment. `reset(rng, sampler)` / `step(state, action, sampler)`."""

    def __init__(self, command: MotionLibrary, getup: MotionLibrary, config: EnvConfig = EnvConfig(),
                 mj_model: mujoco.MjModel | None = None, robot: RobotSpec | None = None, num_envs: int | None = None):
        """The MJX implementation ("jax" / "warp") is ``config.physics_impl``. ``num_envs``: the
        batch the caller vmaps over; warp needs it (one contact table for all worlds)."""
        self.cfg = config
        robot = robot or get_robot(config.robot)
        self.robot = robot
        self.layout = O.make_layout(robot, config.history)
        P.check_impl(config.physics_impl)  # one-line ValueError before anything is built
        if mj_model is not None and not config.explicit_pairs:
            raise ValueError("env.explicit_pairs=False builds its own model; pass no mj_model")
        self.mj_model = mj_model or robot.mj_model(explicit_pairs=config.explicit_pairs)
        if config.solver_iterations:
            self.mj_model = copy.copy(self.mj_model) if mj_model is not None else self.mj_model
            self.mj_model.opt.iterations = config.solver_iterations
        robot.check_model(self.mj_model)
        self.impl = config.physics_impl
        self.mjx_model = P.put_model(self.mj_model, impl=self.impl, graph_mode=config.warp_graph_mode)
        self.warp_budget = None
        if self.impl == "warp":
            if num_envs is None:
                raise ValueError("env.physics_impl=warp: G1Env needs num_envs (MuJoCo Warp sizes one contact "
                                 "table for all worlds)")
            self.warp_budget = P.warp_budget(self.mj_model, num_envs, config.warp_contacts_per_env, config.warp_njmax)
        self.cmd = command
        self.get = getup
        m = self.mj_model
        self.dt = robot.control_dt
        self.n_substeps = int(round(self.dt / m.opt.timestep))
        self.horizon = int(round(config.regime.episode_seconds / self.dt))
        self.key_body_ids = np.array([m.body(n).id for n in robot.key_bodies])
        self.anchor_key = robot.anchor_key
        self.ee_keys = robot.ee_keys
        self.root_body = m.body(robot.root_body).id
        jr = m.jnt_range[1:]
        mid, half = jr.mean(1), 0.5 * (jr[:, 1] - jr[:, 0])
        soft = config.rewards.soft_joint_limit
        self.joint_lo = jnp.asarray(jr[:, 0], jnp.float32)
        self.joint_hi = jnp.asarray(jr[:, 1], jnp.float32)
        self.soft_lo = jnp.asarray(mid - soft * half, jnp.float32)
        self.soft_hi = jnp.asarray(mid + soft * half, jnp.float32)
        self.floor_geom = m.geom(robot.floor_geom).id
        self.robot_geoms, self.geom_radius, self.geom_half = robot_geom_extent(m, robot.floor_geom)
        assert len(self.robot_geoms) == self.layout.critic_size_of("floor_contact"), "layout / MJCF geom count"
        self.torso_body = m.body(robot.anchor_body).id
        # the robot's nominal weight (N), the unit of the assist curriculum's force
        self.robot_weight = float(np.sum(m.body_mass) * abs(m.opt.gravity[2]))
        rr = config.reset
        fpb = max(1, int(round(rr.bin_seconds * command.fps)))
        self.cmd_bins = BinTable.build(command.offsets, command.lengths, fpb)
        self.get_bins = BinTable.build(getup.offsets, getup.lengths, fpb)
        # the recovery resets' draw table: the whole segments, or their last getup_start_last_s
        self.get_start_bins = self.get_bins if rr.getup_start_last_s <= 0.0 else last_frames(
            self.get_bins, getup.offsets, getup.lengths, max(1, int(round(rr.getup_start_last_s * command.fps))))
        self.cmd_clip_of_frame = jnp.asarray(np.repeat(np.arange(len(command.lengths)), np.asarray(command.lengths)))
        self.get_clip_of_frame = jnp.asarray(np.repeat(np.arange(len(getup.lengths)), np.asarray(getup.lengths)))
        self.default_pos = jnp.asarray(robot.default_joint_pos)
        self.action_scale = jnp.asarray(robot.action_scale)
        self.num_joints = robot.num_joints
        self._data0 = P.make_data(self.mjx_model, self.mj_model, self.warp_budget)
        self._noise_scale = self.layout.noise_scale(config.noise)
        self._actor_mask = self.layout.actor_mask.astype(bool)
        self._check_library(command, "command")
        self._check_library(getup, "get-up")

    def _check_library(self, lib: MotionLibrary, what: str):
        r = self.robot
        if tuple(lib.body_names[i] for i in lib.key_body_ids) != r.key_bodies:
            raise ValueError(f"{what} motion library must hold the {r.num_key_bodies} key bodies {r.key_bodies}")
        if lib.joint_pos.shape[-1] != r.num_joints:
            raise ValueError(f"{what} motion library has {lib.joint_pos.shape[-1]} joints; {r.name} has {r.num_joints}")
        if abs(lib.fps - r.control_hz) > 1e-6:
            raise ValueError(f"{what} motion library is at {lib.fps} fps; the env needs {r.control_hz:g} fps motions")

    # ------------------------------------------------------------------ sampler
    def init_sampler(self) -> SamplerState:
        return SamplerState.init(self.cmd_bins, self.get_bins)

    # ------------------------------------------------------------------ references
    def _ref(self, lib: MotionLibrary, gidx) -> ReferenceFrame:
        """Key-body reference frame at a global frame index of `lib`."""
        return lib.reference(gidx)

    def _cmd_ref(self, state_clip, frame, align_xy) -> ReferenceFrame:
        g = self.cmd.offsets[state_clip] + frame
        r = self._ref(self.cmd, g)
        return r.replace(pos=r["pos"] + jnp.concatenate([align_xy, jnp.zeros(1)]))

    def _get_ref(self, clip, frame):
        return self._ref(self.get, self.get.offsets[clip] + frame)

    # ------------------------------------------------------------------ robot view
    def robot_view(self, data) -> dict:
        """Robot quantities used by observations and rewards (same code for MuJoCo and MJX)."""
        return robot_view(data.qpos, data.qvel, data.xpos, data.xquat, data.cvel, data.subtree_com,
                          self.key_body_ids, self.root_body)

    # ------------------------------------------------------------------ randomization
    def _sample_randomization(self, rng) -> Randomization:
        return sample_randomization(rng, self.cfg.randomization, self.mj_model, self.robot_geoms, self.num_joints)

    def model_for(self, rand: Randomization) -> mjx.Model:
        """The per-env randomized model (vmapped over envs by the caller's vmap)."""
        return randomized_model(self.mjx_model, rand, self.torso_body, self.cfg.randomization.enabled)

    # ------------------------------------------------------------------ recovery reset
    def _perturbed_qpos_qvel(self, rng, ref):
        """State from a reference frame, perturbed by the recovery-reset table."""
        return perturbed_qpos_qvel(rng, ref, self.cfg.reset, self.robot.root_key, self.joint_lo, self.joint_hi)

    def _lift_above_floor(self, model, data):
        """A reset never starts inside the floor: lift the root so the lowest point is >= margin."""
        data = P.kinematics(model, data)
        low = jnp.min(self._geom_lowest_z(data))
        dz = jnp.maximum(0.0, self.cfg.reset.floor_margin - low)
        # A vertical root shift moves every frame by dz: shift the kinematics instead of redoing it.
        # (The world body 0 and the floor geom stay put; every site and joint belongs to the robot.)
        g = jnp.asarray(self.robot_geoms)
        up = lambda x: x.at[..., 2].add(dz)
        data = data.replace(qpos=data.qpos.at[2].add(dz), xpos=data.xpos.at[1:, 2].add(dz),
                            xipos=data.xipos.at[1:, 2].add(dz), geom_xpos=data.geom_xpos.at[g, 2].add(dz),
                            site_xpos=up(data.site_xpos), xanchor=up(data.xanchor))
        return P.com(model, data)

    def _geom_lowest_z(self, data):
        """Lowest world z of each robot collision geom (spheres and capsules)."""
        return lowest_geom_z(data.geom_xpos[self.robot_geoms, 2], data.geom_xmat[self.robot_geoms][:, 2, 2],
                             self.geom_radius, self.geom_half)

    def reset(self, rng, sampler: SamplerState | None = None) -> State:
        """Half tracking resets on the dance command, half recovery resets on a get-up clip."""
        cfg = self.cfg
        ks = jax.random.split(rng, 9)
        mix = cfg.reset.adaptive_mix if sampler is not None else 0.0
        cmd_fail = sampler.cmd_failure if sampler is not None else jnp.zeros(self.cmd_bins.num_bins)
        get_fail = sampler.get_failure if sampler is not None else jnp.zeros(self.get_bins.num_bins)
        is_recovery = jax.random.uniform(ks[0]) < cfg.reset.recovery_fraction
        # Tracking resets draw the command frame from the adaptive sampler; recovery resets draw
        # the get-up frame from it and a uniformly random live command.
        cmd_adaptive, _ = sample_frame(ks[1], bin_probabilities(cmd_fail, self.cmd_bins, mix), self.cmd_bins)
        cmd_uniform, _ = sample_frame(ks[8], bin_probabilities(cmd_fail, self.cmd_bins, 0.0), self.cmd_bins)
        cmd_g = jnp.where(is_recovery, cmd_uniform, cmd_adaptive)
        get_g, _ = sample_frame(ks[2], bin_probabilities(get_fail, self.get_start_bins, mix), self.get_start_bins)
        cmd_clip = self.cmd_clip_of_frame[cmd_g]
        get_clip = self.get_clip_of_frame[get_g]
        cmd_frame = cmd_g - self.cmd.offsets[cmd_clip]
        get_frame = get_g - self.get.offsets[get_clip]

        cmd_raw = self._ref(self.cmd, cmd_g)
        get_ref = self._ref(self.get, get_g)
        src = jax.tree.map(lambda a, b: jnp.where(is_recovery, a, b), get_ref, cmd_raw)
        qpos, qvel = self._perturbed_qpos_qvel(ks[3], src)
        rand = self._sample_randomization(ks[4])
        model = self.model_for(rand)
        data = self._data0.replace(qpos=qpos, qvel=qvel)
        data = self._lift_above_floor(model, data)
        data = data.replace(ctrl=qpos[7:])
        # Recovery resets: the live command is placed at the robot (anchor xy, as the transition
        # re-alignment does).
        anchor_xy = data.xpos[self.torso_body, :2]
        align = jnp.where(is_recovery, anchor_xy - cmd_raw["pos"][self.anchor_key, :2], jnp.zeros(2))
        recovered_like = is_recovery & (data.qpos[2] >= cfg.regime.recovered_like_height * cmd_raw["pos"][self.robot.root_key, 2])
        regime = jnp.where(is_recovery, RECOVERY, TRACKING).astype(jnp.int32)
        push = self._push_countdown(ks[5])
        zero = jnp.zeros((), jnp.int32)
        lay = self.layout
        state = State(
            data=data, actor_hist=jnp.zeros((lay.history, lay.frame_size)),
            critic_hist=jnp.zeros((lay.history, lay.frame_size)), critic_obs=jnp.zeros(lay.critic_size),
            regime=regime, cmd_clip=cmd_clip, cmd_frame=cmd_frame, get_clip=get_clip,
            get_frame=get_frame, align_xy=align, steps=zero, err_steps=zero, trans_steps=zero,
            recovered_like=recovered_like, last_action=jnp.zeros(self.num_joints), push_countdown=push, rand=rand,
            start_library=is_recovery.astype(jnp.int32),
            assist=jnp.asarray(1.0 if cfg.regime.assist_weight > 0.0 else 0.0, jnp.float32),
            ep_return=jnp.zeros(()), ep_track=jnp.zeros(()),
            ep_budget=jnp.minimum(self.horizon, self.cmd.lengths[cmd_clip] - 1 - cmd_frame).astype(jnp.int32),
            rng=ks[6], reward=jnp.zeros(()), done=jnp.zeros(()),
            truncation=jnp.zeros(()), info=self._empty_info())
        frame_a, frame_c, crit = self._observe(state, ks[7])
        # The history starts filled with the first frame (no zero padding the robot never sees).
        state = state.replace(
            actor_hist=jnp.tile(frame_a, (lay.history, 1)), critic_hist=jnp.tile(frame_c, (lay.history, 1)))
        return state.replace(critic_obs=self._critic_obs(state, crit))

    def _push_countdown(self, rng):
        lo, hi = self.cfg.randomization.push_interval_s
        return jax.random.randint(rng, (), int(lo / self.dt), int(hi / self.dt) + 1)

    # ------------------------------------------------------------------ observations
    def _observe(self, state: State, rng):
        """One actor frame (corrupted), one critic frame (clean, get-up filled), critic extras."""
        inputs = self._obs_inputs(state)
        critic_frame = self.layout.frame_from(inputs)  # each block from its producer (`obs.make_layout`)
        clean = jnp.where(self._actor_mask, critic_frame, 0.0)  # the actor's hidden blocks are exact zeros
        noisy = clean + self._noise(rng) + self._encoder_offset(state.rand)
        return noisy, critic_frame, inputs

    def _obs_inputs(self, state: State) -> dict:
        """What the observation producers read (`features`): the robot view, both references."""
        return dict(view=self.robot_view(state.data), anchor=self.anchor_key, last_action=state.last_action,
                    default_joint_pos=self.default_pos,
                    command=self._cmd_ref(state.cmd_clip, state.cmd_frame, state.align_xy),
                    getup=self._get_ref(state.get_clip, state.get_frame))

    def _encoder_offset(self, rand: Randomization):
        o = jnp.zeros(self.layout.frame_size)
        return o.at[self.layout.frame_slice("joint_pos_minus_default")].set(rand.joint_offset)

    def _noise(self, rng):
        n = self.layout.frame_size
        if not self.cfg.noise.enabled:
            return jnp.zeros(n)
        return jnp.asarray(self._noise_scale) * jax.random.uniform(rng, (n,), minval=-1.0, maxval=1.0)

    def _critic_obs(self, state: State, inputs: dict) -> jax.Array:
        """The clean history frames, then the privileged extras, each from its producer."""
        extras = self.layout.critic_extras_from({**inputs, **self._critic_inputs(state)})
        out = jnp.concatenate([state.critic_hist.reshape(-1), extras])
        assert out.shape == (self.layout.critic_size,), (out.shape, self.layout.critic_layout)
        return out

    def _critic_inputs(self, state: State) -> dict:
        """What the critic-extra producers read beyond the frame inputs (`features.regime_and_timers` ...)."""
        return dict(
            geom_lowest_z=self._geom_lowest_z(state.data), rand=state.rand, regime=state.regime,
            alpha=self._alpha(state), recovery_error_timer=state.err_steps * self.dt / self.cfg.regime.recovery_timeout_s,
            getup_phase=state.get_frame / jnp.maximum(self.get.lengths[state.get_clip] - 1, 1),
            command_phase=state.cmd_frame / jnp.maximum(self.cmd.lengths[state.cmd_clip] - 1, 1))

    def _transition_alpha(self, trans_steps):
        """alpha_t of the transition: 0 -> 1 linearly over `transition_seconds`."""
        return jnp.clip(trans_steps * self.dt / self.cfg.regime.transition_seconds, 0.0, 1.0)

    def _alpha(self, state: State):
        return jnp.where(state.regime == TRANSITION, self._transition_alpha(state.trans_steps),
                         jnp.where(state.regime == TRACKING, 1.0, 0.0))

    # ------------------------------------------------------------------ step
    def step(self, state: State, action: jax.Array, sampler: SamplerState | None = None,
             reset_state: State | None = None) -> State:
        """One control step with auto-reset: the named phases of the module docstring.

        `reset_state`: an episode that ends is replaced by this state; by default a fresh
        `reset` is computed inside the step (under vmap it is then computed for every env on
        every step). The trainer passes one pre-computed reset per env for the whole rollout
        (a reset pool), which removes that cost from the step.
        """
        rng, k_push, k_obs, k_reset, k_cd = jax.random.split(state.rng, 5)
        data, action, push_countdown = self._physics(state, action, k_push, k_cd)
        nxt, info, reward, phases = self.successor(state, data, action, push_countdown, k_obs)
        return self._reset_done(nxt, info, reward, phases["reg"], rng, k_reset, sampler, reset_state)

    def successor(self, state: State, data, action, push_countdown, k_obs, contact_terms: bool = True):
        """Phases 2-6 on a given successor physics state ``data`` (positions and velocities
        computed): references, terms, regimes, rewards, observations; no reset. Returns
        ``(next state, info, reward, phases)`` with ``phases = {ref, kern, reg}``.

        The env's step calls it after the MJX substeps; the world-model learner
        (`learning.wm`) calls it on a predicted state, where it is the analytic, differentiable
        reward: ``contact_terms=False`` then leaves out the two terms a kinematic state cannot
        give (``self_collision`` reads the collision pass, ``power`` the actuator forces)."""
        ref = self._references(state, data)
        kern = self._terms(ref)
        reg = self._regimes(state, data, ref, kern)
        reward, terms = self._rewards(state, data, action, kern, reg, contact_terms)
        nxt, info = self._observations(state, data, action, push_countdown, ref, kern, reg, reward, terms, k_obs)
        return nxt, info, reward, dict(ref=ref, kern=kern, reg=reg)

    def _physics(self, state: State, action, k_push, k_cd):
        """Push (domain randomization), clipped action -> PD targets, the substeps, kinematics."""
        cfg = self.cfg
        model = self.model_for(state.rand)
        data = state.data
        # Pushes during tracking (domain randomization): set a random root velocity change.
        if cfg.randomization.enabled:
            rc = cfg.randomization
            lim = jnp.array([rc.push_lin_vel_xy, rc.push_lin_vel_xy, rc.push_lin_vel_z,
                             rc.push_ang_vel_rp, rc.push_ang_vel_rp, rc.push_ang_vel_yaw])
            do_push = (state.push_countdown <= 0) & (state.regime == TRACKING)
            dv = jax.random.uniform(k_push, (6,), minval=-lim, maxval=lim) * do_push
            data = data.replace(qvel=data.qvel.at[:6].add(dv))
            push_countdown = jnp.where(state.push_countdown <= 0, self._push_countdown(k_cd),
                                       state.push_countdown - 1)
        else:
            push_countdown = state.push_countdown
        if cfg.regime.assist_weight > 0.0:  # the assist curriculum's upward force at the torso (N)
            up = self.assist_share(state.regime, state.recovered_like, state.assist) * self.robot_weight
            data = data.replace(xfrc_applied=data.xfrc_applied.at[self.torso_body, 2].set(up))
        action = jnp.clip(action, -cfg.action_clip, cfg.action_clip)
        data = data.replace(ctrl=self.default_pos + self.action_scale * action)
        data = P.step(model, data, self.n_substeps)
        data = P.positions_and_velocities(model, data)  # xpos/cvel of the new state, as the evaluator
        return data, action, push_countdown

    def assist_share(self, regime, recovered_like, level):
        """The assist curriculum's upward force at the torso as a share of the robot's weight:
        level x ``assist_weight`` in the recovery regime of a down start, else 0."""
        on = (regime == RECOVERY) & ~recovered_like
        return jnp.where(on, level * self.cfg.regime.assist_weight, 0.0)

    def _assist_level(self, state: State, recovered, recovery_failed):
        """The env's next assist level: ``assist_step`` down after a down-start recovery success,
        up after a time-out, in [0, 1]; 0 with the curriculum off."""
        rg = self.cfg.regime
        if rg.assist_weight <= 0.0:
            return state.assist
        down = ~state.recovered_like
        delta = rg.assist_step * ((recovery_failed & down).astype(jnp.float32) - (recovered & down).astype(jnp.float32))
        return jnp.clip(state.assist + delta, 0.0, 1.0)

    def _references(self, state: State, data) -> dict:
        """The live command and the hidden get-up reference both advance one frame; rewards are
        computed on the successor state against the references at the new frame."""
        cmd_len = self.cmd.lengths[state.cmd_clip]
        get_len = self.get.lengths[state.get_clip]
        cmd_frame = jnp.minimum(state.cmd_frame + 1, cmd_len - 1)
        get_frame = jnp.minimum(state.get_frame + 1, get_len - 1)
        return dict(cmd_len=cmd_len, cmd_frame=cmd_frame, get_frame=get_frame, view=self.robot_view(data),
                    cmd=self._cmd_ref(state.cmd_clip, cmd_frame, state.align_xy),
                    get=self._get_ref(state.get_clip, get_frame),
                    get_last=self._get_ref(state.get_clip, get_len - 1))

    def _terms(self, ref: dict) -> dict:
        """Kernel similarities to the command, the get-up reference and the get-up's last frame."""
        kc = self.cfg.rewards.kernel
        view = ref["view"]
        k_cmd, cmd_terms = tracking_kernel(view, ref["cmd"], kc, self.anchor_key, height_only=False)
        k_get, get_terms = tracking_kernel(view, ref["get"], kc, self.anchor_key, height_only=True)
        _, term_terms = tracking_kernel(view, ref["get_last"], kc, self.anchor_key, height_only=True)
        # Target error and terminal similarity judge the pose only: with both robot and reference
        # still, the velocity families alone would score 0.4 and hide a robot lying motionless.
        fam = SIMILARITY_FAMILIES[self.cfg.regime.recovery_similarity]
        return dict(k_cmd=k_cmd, cmd_terms=cmd_terms, k_get=k_get,
                    s_get=pose_similarity(get_terms, kc, fam), s_term=pose_similarity(term_terms, kc, fam))

    def _regimes(self, state: State, data, ref: dict, kern: dict) -> dict:
        """Regime switches, then terminations (BeyondMimic's, in the tracking regime only)."""
        cfg = self.cfg
        view, cmd = ref["view"], ref["cmd"]
        regime = state.regime
        in_rec, in_trans, in_track = regime == RECOVERY, regime == TRANSITION, regime == TRACKING
        err_steps = jnp.where(in_rec & (kern["s_get"] < cfg.regime.recovery_error_similarity), state.err_steps + 1, 0)
        recovery_failed = in_rec & (err_steps * self.dt >= cfg.regime.recovery_timeout_s)
        recovered = in_rec & (kern["s_term"] >= cfg.regime.terminal_similarity) & ~recovery_failed
        # Transition start: re-align the command horizontally to the recovered pose.
        new_align = jnp.where(recovered, view["pos"][self.anchor_key, :2] - (cmd["pos"][self.anchor_key, :2]
                                                                           - state.align_xy), state.align_xy)
        trans_steps = jnp.where(recovered, 0, jnp.where(in_trans, state.trans_steps + 1, state.trans_steps))
        trans_done = in_trans & (trans_steps * self.dt >= cfg.regime.transition_seconds)
        new_regime = jnp.where(recovered, TRANSITION, jnp.where(trans_done, TRACKING, regime)).astype(jnp.int32)

        # the tracking termination table (`terminations.py`), in the tracking regime only
        ends = T.evaluate(T.TerminationContext(view=view, cmd=cmd, anchor=self.anchor_key, ee_keys=self.ee_keys),
                          cfg.regime)
        tracking_failed = in_track & jnp.any(jnp.stack(list(ends.values())))
        nan = T.diverged(data.qpos, data.qvel)  # non-finite or diverged physics: ends the episode, reward 0
        failed = tracking_failed | recovery_failed | nan
        steps = state.steps + 1
        timeout = (steps >= self.horizon) | (ref["cmd_frame"] >= ref["cmd_len"] - 1)
        done = failed | timeout
        truncation = timeout & ~failed
        assist = self._assist_level(state, recovered, recovery_failed)
        return dict(err_steps=err_steps, recovery_failed=recovery_failed, recovered=recovered, new_align=new_align,
                    assist=assist,
                    trans_steps=trans_steps, new_regime=new_regime, in_track=in_track, tracking_ends=ends,
                    tracking_failed=tracking_failed, nan=nan, failed=failed,
                    steps=steps, timeout=timeout, done=done, truncation=truncation)

    def _rewards(self, state: State, data, action, kern: dict, reg: dict, contact_terms: bool = True):
        """The named-term table of `rewards.py` (per-second weights x dt); zero on a non-finite or
        diverged state (`terminations.diverged`).
        ``contact_terms=False``: ``self_collision`` and ``power`` are 0 (a kinematic state, `successor`)."""
        zero = jnp.zeros(())
        ctx = R.RewardContext(
            regime=state.regime, alpha=self._transition_alpha(reg["trans_steps"]), k_cmd=kern["k_cmd"],
            k_get=kern["k_get"], action=action, last_action=state.last_action, joint_pos=data.qpos[7:],
            soft_lo=self.soft_lo, soft_hi=self.soft_hi,
            self_contacts=self._self_collisions(data) if contact_terms else zero,
            joint_power=jnp.sum(jnp.abs(data.actuator_force * data.qvel[6:])) if contact_terms else zero,
            recovered=reg["recovered"])
        reward, terms = R.compute(ctx, self.cfg.rewards, self.dt)
        nan = reg["nan"]
        return jnp.where(nan, 0.0, reward), {k: jnp.where(nan, 0.0, v) for k, v in terms.items()}

    def _observations(self, state: State, data, action, push_countdown, ref: dict, kern: dict, reg: dict,
                      reward, terms: dict, k_obs):
        """The successor state, its actor / critic history and the step's info."""
        # Gate target y_t of this sample (obs_t was observed in the pre-step regime); privileged,
        # exposed in info only.
        gate_target = gate_target_of(state.regime, self._alpha(state), state.recovered_like)
        nxt = state.replace(data=data, regime=reg["new_regime"], cmd_frame=ref["cmd_frame"],
                            get_frame=ref["get_frame"], align_xy=reg["new_align"], steps=reg["steps"],
                            err_steps=reg["err_steps"], trans_steps=reg["trans_steps"], last_action=action,
                            push_countdown=push_countdown, assist=reg["assist"],
                            ep_track=state.ep_track + jnp.where(state.regime == TRACKING, kern["k_cmd"], 0.0)
                            / self.cfg.rewards.kernel.total_weight)
        frame_a, frame_c, crit = self._observe(nxt, k_obs)
        nxt = nxt.replace(actor_hist=jnp.concatenate([state.actor_hist[1:], frame_a[None]]),
                          critic_hist=jnp.concatenate([state.critic_hist[1:], frame_c[None]]))
        nxt = nxt.replace(critic_obs=self._critic_obs(nxt, crit))
        in_track, nan = reg["in_track"], reg["nan"]
        causes = dict(**{n: in_track & v for n, v in reg["tracking_ends"].items()},
                      recovery_timeout=reg["recovery_failed"] & ~nan,
                      recovery_success=reg["recovered"], time_out=reg["truncation"], nonfinite=nan)
        # Failure-adaptive sampler: the phase bin this step is in (get-up bins while recovering,
        # command bins otherwise), so a failure is credited to the bin where it happened.
        in_get_lib = state.regime == RECOVERY
        sampler_bin = jnp.where(
            in_get_lib, self.get_bins.frame_bin[self.get.offsets[state.get_clip] + ref["get_frame"]],
            self.cmd_bins.frame_bin[self.cmd.offsets[state.cmd_clip] + ref["cmd_frame"]])
        info = dict(
            reward_task=sum(terms[n] for n in R.TASK_TERMS), k_cmd=kern["k_cmd"], k_get=kern["k_get"],
            s_term=kern["s_term"], reward_terms=terms, termination=causes,
            sampler_library=in_get_lib.astype(jnp.int32), sampler_bin=sampler_bin.astype(jnp.int32),
            **{f"k_{n}": v for n, v in kern["cmd_terms"].items()},
            gate_target=gate_target, regime=state.regime, is_transition=(state.regime == TRANSITION),
            recovered=reg["recovered"], recovery_failed=reg["recovery_failed"],
            tracking_failed=reg["tracking_failed"], failed=reg["failed"], timeout=reg["truncation"],
            episode_length=reg["steps"], episode_return=state.ep_return + reward,
            # normalized tracking return of the episode: sum of K_cmd / sum(w) over its tracking
            # steps / the steps it could have lasted; 1 = the whole command tracked perfectly
            episode_tracking_return=nxt.ep_track / jnp.maximum(state.ep_budget, 1),
            start_library=state.start_library,
            # the assist curriculum: this env's level, and the force share acting during the step
            assist_level=state.assist,
            assist_share=self.assist_share(state.regime, state.recovered_like, state.assist),
            # MuJoCo Warp budget overflow bits of this step's substeps (0 under jax; physics.py)
            physics_overflow=P.overflow(data),
            # the successor's critic obs before any auto-reset: a time-out bootstraps from it
            final_critic_obs=nxt.critic_obs)
        return nxt, info

    def _reset_done(self, nxt: State, info: dict, reward, reg: dict, rng, k_reset, sampler, reset_state):
        """Auto-reset: one lax.scan rollout never leaves jit. (A pooled reset gets this step's key,
        so reusing a pool entry does not replay its noise.)"""
        done, truncation = reg["done"], reg["truncation"]
        fresh = self.reset(k_reset, sampler) if reset_state is None else reset_state.replace(rng=k_reset)
        nxt = nxt.replace(rng=rng, reward=reward, done=done.astype(jnp.float32),
                          truncation=truncation.astype(jnp.float32), ep_return=info["episode_return"], info=info)
        fresh = fresh.replace(info=info)
        # The physics state merges through `physics.where` (warp's shared contact table).
        out = jax.tree.map(lambda r, s: jnp.where(done, r, s), fresh.replace(data=None), nxt.replace(data=None))
        out = out.replace(data=P.where(done, fresh.data, nxt.data), assist=nxt.assist)  # the level outlives episodes
        return out.replace(reward=reward, done=done.astype(jnp.float32),
                           truncation=truncation.astype(jnp.float32))

    def _self_collisions(self, data) -> jax.Array:
        return P.self_contact_count(data, self.floor_geom)

    def _empty_info(self) -> dict:
        """Info with the same structure `step` writes (so states stack in lax.scan)."""
        f, b, i = jnp.zeros(()), jnp.zeros((), bool), jnp.zeros((), jnp.int32)
        terms = {f"k_{n}": f for n in KERNEL_TERMS}
        return dict(reward_task=f, k_cmd=f, k_get=f, s_term=f, reward_terms={n: f for n in R.TERM_NAMES},
                    termination={n: b for n in TERMINATION_CAUSES}, sampler_library=i, sampler_bin=i,
                    **terms, gate_target=jnp.array([1.0, 0.0]), regime=i,
                    is_transition=b, recovered=b, recovery_failed=b, tracking_failed=b, failed=b, timeout=b,
                    episode_length=i, episode_return=f, episode_tracking_return=f, start_library=i,
                    assist_level=f, assist_share=f, physics_overflow=i,
                    final_critic_obs=jnp.zeros(self.layout.critic_size))
