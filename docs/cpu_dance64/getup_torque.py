"""The measurement record of README "Can a get-up succeed at all?": the LAFAN1 get-up segments
replayed open loop in plain MuJoCo from their first (landed) frame, the reference's next-frame
joint positions as the position actuators' targets, at scaled PD gains and force limits.

    python docs/cpu_dance64/getup_torque.py [KP_SCALE:FORCE_SCALE[:ASSIST] ...] [--segments N]

Default arms 1:1 (the G1 as trained: BeyondMimic's gains, the effort limits), 4:1, 16:1, 4:10,
16:10, 64:10. ASSIST (default 0) adds an upward force of that fraction of the robot's weight at
the torso, all trial long (HoST's assisting force, fixed instead of annealed). Damping is scaled by sqrt(KP_SCALE) (the same damping ratio). Each trial runs the
segment's duration plus the 2.0-s recovery timeout, no noise, no randomization. Per arm: how many
trials stand (pelvis >= 0.8 x the default pose's standing height with the torso upright, up-axis
z >= 0.9, for 0.5 s), the peak pelvis height, and the share of the (substep, joint) samples whose
actuator force sits at its limit, with the joints most often at it.
"""
import sys

import mujoco
import numpy as np

from stablemimic_jax.config import make_config
from stablemimic_jax.evaluation.policy import ZeroPolicy
from stablemimic_jax.evaluation.protocol import Reference
from stablemimic_jax.evaluation.runner import Runner
from stablemimic_jax.motion.library import load_motions, segment_getups
from stablemimic_jax.paths import lafan_dir
from stablemimic_jax.robots import get_robot

args = sys.argv[1:]
nseg = None
if "--segments" in args:
    i = args.index("--segments")
    nseg, args = int(args[i + 1]), args[:i] + args[i + 2:]
arms = [(tuple(float(v) for v in a.split(":")) + (0.0,))[:3] for a in args] or [(1, 1, 0), (4, 1, 0), (16, 1, 0), (4, 10, 0), (16, 10, 0), (64, 10, 0)]
getups = tuple(str(p) for p in sorted(lafan_dir().glob("fallAndGetUp*.csv")))
cfg = make_config("moe", getup_motions=getups)
robot = get_robot(cfg.env.robot)
refs = [Reference.from_motion(s, robot) for s in segment_getups(load_motions(list(getups)), robot)[0]]
segs = range(len(refs)) if nseg is None else np.linspace(0, len(refs) - 1, nseg).astype(int)
stand_h = 0.8 * robot.stand_height
n_sub = robot.n_substeps


def trial(runner, c, assist=0.0):
    m, d, ref = runner.model, runner.data, refs[c]
    torso = runner.torso_body
    runner.set_state(ref, 0)  # the evaluator's start from a reference frame (the env's reset lift)
    d.xfrc_applied[torso, 2] = assist * float(np.sum(m.body_mass)) * -m.opt.gravity[2]
    steps = ref.length + int(round(cfg.env.regime.recovery_timeout_s / robot.control_dt))
    peak, run, stood = 0.0, 0, False
    sat = np.zeros(m.nu)
    for t in range(steps):
        d.ctrl[:] = ref.joint_pos[min(t + 1, ref.length - 1)]
        for _ in range(n_sub):
            mujoco.mj_step(m, d)
            sat += np.abs(d.actuator_force) >= 0.99 * m.actuator_forcerange[:, 1]
        h = d.qpos[2]
        up = d.xmat[torso].reshape(3, 3)[2, 2]
        peak = max(peak, h)
        run = run + 1 if (h >= stand_h and up >= 0.9) else 0
        stood = stood or run >= int(0.5 / robot.control_dt)
        if not np.all(np.isfinite(d.qpos)):
            break
    return stood, peak, sat, steps * n_sub


for kp_s, f_s, assist in arms:
    m = robot.mj_model()
    m.actuator_gainprm[:, 0] *= kp_s
    m.actuator_biasprm[:, 1] *= kp_s
    m.actuator_biasprm[:, 2] *= np.sqrt(kp_s)
    m.actuator_forcerange[:] *= f_s
    runner = Runner(ZeroPolicy(robot), model=m, robot=robot)
    res = [trial(runner, c, assist) for c in segs]
    stood = sum(r[0] for r in res)
    peaks = np.array([r[1] for r in res])
    sat = sum(r[2] for r in res)
    samples = sum(r[3] for r in res)
    top = np.argsort(-sat)[:4]
    print(f"kp x{kp_s:g}, force limit x{f_s:g}" + (f", assist {assist:g} x weight" if assist else "") + f": stood {stood} of {len(res)}; peak pelvis median {np.median(peaks):.2f} m "
          f"(standing: {stand_h:.2f}); at the force limit {sat.sum() / (samples * m.nu):.3f} of the samples, most: "
          + ", ".join(f"{m.actuator(int(j)).name} {sat[j] / samples:.2f}" for j in top), flush=True)
