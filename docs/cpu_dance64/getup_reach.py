"""The measurement record of README "Can a get-up succeed at all?": what the recovery regime asks
of a robot, from the get-up library alone (kinematics, no physics, no policy).

    python docs/cpu_dance64/getup_reach.py [pose|posture] [GETUP CSVs...]

For each reading of the recovery similarity (``env.regime.recovery_similarity``; default: both)
over the fall-to-stand segments of the get-up clips (default the six LAFAN1 ones):
  * instant: the share of reset frames already within the terminal similarity of their
    segment's last frame (a recovery reset there succeeds on its first step);
  * stand: the similarity of a robot standing in the G1's default pose (turned to the
    reference's heading) to each segment's last frame, and how many segments it would end;
  * still: a robot that stays in a segment's first pose while the hidden reference advances:
    how long the reference stays within the target-error similarity, so the time a get-up from
    there may take is that plus the 2.0-s timeout, against the subject's own duration;
  * lag: the largest lag (s) behind the reference that stays within the target-error similarity
    for 90 % of a segment's frames (a robot doing the subject's get-up, late by that much).
"""
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from stablemimic_jax import math as M
from stablemimic_jax.config import make_config
from stablemimic_jax.envs.kernels import SIMILARITY_FAMILIES, pose_similarity, tracking_kernel
from stablemimic_jax.learning.common import load_libraries
from stablemimic_jax.paths import lafan_dir
from stablemimic_jax.robots import get_robot

args = sys.argv[1:]
readings = [a for a in args if a in SIMILARITY_FAMILIES] or list(SIMILARITY_FAMILIES)
getups = tuple(a for a in args if a not in SIMILARITY_FAMILIES) or tuple(
    str(p) for p in sorted(lafan_dir().glob("fallAndGetUp*.csv")))
cfg = make_config("moe", getup_motions=getups)
_, get = load_libraries(cfg)
robot = get_robot(cfg.env.robot)
kc, rg, anchor = cfg.env.rewards.kernel, cfg.env.regime, robot.anchor_key
kb = np.asarray(get.key_body_ids)
off, lens = np.asarray(get.offsets), np.asarray(get.lengths)
fps = float(get.fps)


def frame(i):
    return dict(pos=get.body_pos_w[i][kb], quat=get.body_quat_w[i][kb], lin_vel=get.body_lin_vel_w[i][kb],
                ang_vel=get.body_ang_vel_w[i][kb])


m = robot.mj_model()
d = mujoco.MjData(m)
d.qpos[:3], d.qpos[3:7], d.qpos[7:] = [0, 0, robot.stand_height], [1, 0, 0, 0], robot.default_joint_pos
mujoco.mj_forward(m, d)
kid = np.array([m.body(n).id for n in robot.key_bodies])
stand = dict(pos=jnp.asarray(d.xpos[kid]), quat=jnp.asarray(d.xquat[kid]), lin_vel=jnp.zeros((len(kid), 3)),
             ang_vel=jnp.zeros((len(kid), 3)))

for reading in readings:
    fam = SIMILARITY_FAMILIES[reading]

    @jax.jit
    def sim(i, j):  # a robot exactly at frame i against the reference at frame j (recovery kernel)
        _, t = tracking_kernel(frame(i), frame(j), kc, anchor, height_only=True)
        return pose_similarity(t, kc, fam)

    @jax.jit
    def sim_stand(j):  # the default standing pose turned to the reference anchor's heading
        r = frame(j)
        dq = M.quat_mul(M.yaw_quat(r["quat"][anchor]), M.quat_conj(M.yaw_quat(stand["quat"][anchor])))
        v = dict(stand, pos=M.quat_rotate(dq[None], stand["pos"]), quat=M.quat_mul(dq[None], stand["quat"]))
        _, t = tracking_kernel(v, r, kc, anchor, height_only=True)
        return pose_similarity(t, kc, fam), t

    vs = jax.vmap(sim)
    instant, s_stand, t_stand, still, lag90 = [], [], [], [], []
    for c in range(len(lens)):
        o, L = int(off[c]), int(lens[c])
        idx = jnp.arange(o, o + L)
        S = np.asarray(jax.vmap(lambda i: vs(jnp.full(L, i), idx))(idx))  # S[f, j]: robot at f, reference at j
        instant.append(S[:, -1] >= rg.terminal_similarity)
        s, t = sim_stand(o + L - 1)
        s_stand.append(float(s))
        t_stand.append({k: float(v) for k, v in t.items()})
        below = S[0] < rg.recovery_error_similarity  # a robot still at the first frame
        still.append((np.where(~below)[0].max() + 1 if (~below).any() else 0) / fps)
        ok = lambda k: np.mean([S[f, min(f + k, L - 1)] >= rg.recovery_error_similarity for f in range(L)])
        lag90.append(max([k for k in range(0, 151, 5) if ok(k) >= 0.9], default=0) / fps)
    inst = np.concatenate(instant)
    ss, dur, still, lag90 = np.array(s_stand), lens / fps, np.array(still), np.array(lag90)
    slack = still + rg.recovery_timeout_s - dur
    print(f"[{reading}: {', '.join(fam)}] {len(lens)} segments, {lens.sum()} frames, "
          f"{dur.min():.1f}-{dur.max():.1f} s (median {np.median(dur):.1f})")
    print(f"  instant: {inst.mean():.3f} of the reset frames within terminal similarity {rg.terminal_similarity}")
    print(f"  stand: default standing pose vs a segment's last frame {np.median(ss):.3f} median "
          f"({ss.min():.3f}-{ss.max():.3f}); >= {rg.terminal_similarity}: {(ss >= rg.terminal_similarity).sum()} "
          f"of {len(ss)}; per family " + ", ".join(
              f"{k} {np.median([t[k] for t in t_stand]):.3f}" for k in fam))
    print(f"  still: a robot still at the first frame stays within {rg.recovery_error_similarity} for "
          f"{np.median(still):.2f} s median ({still.min():.2f}-{still.max():.2f}); with the {rg.recovery_timeout_s} s "
          f"timeout that is {np.median(slack):+.2f} s against the subject's duration (median; shorter in "
          f"{(slack < 0).mean():.2f} of the segments)")
    print(f"  lag: a late copy of the subject's get-up stays within {rg.recovery_error_similarity} on 90 % of the "
          f"frames up to {np.median(lag90):.2f} s late (median; {lag90.min():.2f}-{lag90.max():.2f})", flush=True)
