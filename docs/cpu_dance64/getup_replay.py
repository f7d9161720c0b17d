"""The measurement record of README "Does the `wm` learner learn the get-up at all?": recovery
resets in the training env (MJX, every reset a get-up), stepped with (a) the zero action (PD
targets at the default pose) and (b) the hidden get-up reference's own next-frame joint positions
as PD targets (a perfect open-loop replay of the clip). Counts recovery successes and timeouts of
the first episode of each env.

    python docs/cpu_dance64/getup_replay.py N_ENVS STEPS [GETUP CSVs...]

The starts below 0.8 x the command's pelvis height (``State.recovered_like`` false: down, not
already standing) are counted apart. Extra config overrides (space-separated, as ``--set``) in the environment variable GETUP_SET,
e.g. ``GETUP_SET="env.randomization.kp_scale=4,4"``. ``POLICY=RUN`` adds a third arm: a trained
run's actor (its checkpoint, ``evaluation.policy.load_policy``), its mean action on the env's
(noisy) actor observation; the env is then the run's own (its ``config.json``: motions, env
settings), every reset a get-up, without the assist curriculum's force (``env.regime.assist_weight=0``
unless GETUP_SET says otherwise); ``ONLY_POLICY=1`` runs that arm alone.
"""
import os
import sys
import numpy as np, jax, jax.numpy as jnp
from stablemimic_jax.config import make_config
from stablemimic_jax.envs.env import G1Env
from stablemimic_jax.learning.common import load_libraries
from stablemimic_jax.paths import lafan_dir

n_envs, steps = int(sys.argv[1]), int(sys.argv[2])
getups = tuple(sys.argv[3:]) or tuple(str(p) for p in sorted(lafan_dir().glob("fallAndGetUp*.csv")))
# no assist force (a run's assist curriculum is training-only; GETUP_SET may turn it back on)
overrides = ["env.reset.recovery_fraction=1.0", "env.regime.assist_weight=0", *os.environ.get("GETUP_SET", "").split()]
if os.environ.get("POLICY"):  # the run's own config: its motions and env, every reset a get-up
    import json
    from pathlib import Path
    from stablemimic_jax.config import apply_overrides, config_from_dict
    d = json.loads((Path(os.environ["POLICY"]) / "config.json").read_text())
    d.pop("run_id", None)
    cfg = apply_overrides(config_from_dict(d), overrides)
else:
    cfg = make_config("moe", overrides=overrides, getup_motions=getups)
env = G1Env(*load_libraries(cfg), cfg.env)
get = env.get
reset = jax.jit(jax.vmap(env.reset))
vstep = jax.jit(jax.vmap(env.step))


def replay_action(s):
    g = get.offsets[s.get_clip] + jnp.minimum(s.get_frame + 1, get.lengths[s.get_clip] - 1)
    return (get.joint_pos[g] - env.default_pos) / env.action_scale


arms = [("zero action", jax.vmap(lambda s: jnp.zeros(env.num_joints))), ("replay of the get-up reference", jax.vmap(replay_action))]
if os.environ.get("POLICY"):  # a trained run (its final checkpoint): the actor's mean action, as deployed
    from stablemimic_jax.evaluation.policy import load_policy
    pol = load_policy(os.environ["POLICY"])
    arms.append((f"policy {os.environ['POLICY']}", lambda s: pol._apply(s.obs)[0]))
    if os.environ.get("ONLY_POLICY"):  # skip the two untrained arms
        arms = arms[2:]
for name, act in arms:
    s = reset(jax.random.split(jax.random.PRNGKey(0), n_envs))
    down = ~np.asarray(s.recovered_like)  # started below 0.8 x the command's pelvis height
    first = np.zeros(n_envs, int)  # 0 running, 1 success, 2 timeout, 3 other end
    length = np.zeros(n_envs, int)
    for t in range(steps):
        s = vstep(s, act(s))
        info = s.info
        ok, tmo, done = (np.asarray(info["termination"]["recovery_success"]), np.asarray(info["termination"]["recovery_timeout"]),
                         np.asarray(s.done) > 0)
        new = (first == 0)
        first = np.where(new & ok, 1, np.where(new & tmo, 2, np.where(new & done & ~ok & ~tmo, 3, first)))
        length = np.where(new & (ok | tmo | done), t + 1, length)
    k = [int(np.sum(first == i)) for i in range(4)]
    print(f"{name}: {n_envs} recovery starts, {steps} steps: success {k[1]}, timeout {k[2]}, other end {k[3]}, "
          f"still running {k[0]}; success fraction of ended {k[1] / max(k[1] + k[2], 1):.2f}; "
          f"median steps to success {np.median(length[first == 1]) if k[1] else float('nan'):.0f}; of the "
          f"{int(down.sum())} starts below 0.8 x the command's pelvis height: success {int(np.sum(down & (first == 1)))}, "
          f"timeout {int(np.sum(down & (first == 2)))}", flush=True)
