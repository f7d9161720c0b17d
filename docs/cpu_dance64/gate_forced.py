"""The measurement record of README "The gate is not what ends the balanced run's episodes":
time to the first fall in plain MuJoCo from many start frames of one clip, the actor as trained
against the same actor with its gate forced to the motion expert (the gate's output layer set
to a constant +-30 logit).

    python docs/cpu_dance64/gate_forced.py RUN_DIR CLIP.csv N_STARTS SECONDS
"""
import sys
import numpy as np, jax
from stablemimic_jax.evaluation.policy import JaxPolicy, actor_params_of
from stablemimic_jax.evaluation.runner import Runner
from stablemimic_jax.evaluation.protocol import load_references
from stablemimic_jax.evaluation import metrics as EM
from stablemimic_jax.learning.losses import GATE_MOTION
from stablemimic_jax.runs.checkpoint import load_checkpoint_params, resume_config
from stablemimic_jax.deploy.export import deploy_clips, deploy_layout

run, clip = sys.argv[1], sys.argv[2]
n_starts, seconds = int(sys.argv[3]), float(sys.argv[4])
kind, params, norm = load_checkpoint_params(run)[:3]
tau = 1.0
cfg = resume_config(run)
oc, ac = deploy_clips(cfg)
lay = deploy_layout(cfg)
ap = actor_params_of(params)
bias = np.full(2, -30.0, np.float32); bias[GATE_MOTION] = 30.0
ap_forced = jax.tree.map(lambda x: x, ap)
ap_forced["gate"] = dict(ap["gate"], output={"kernel": ap["gate"]["output"]["kernel"] * 0.0, "bias": bias})
ref = load_references([clip])[0]
steps = int(round(seconds / 0.02))
starts = np.linspace(0, ref.length - steps - 2, n_starts).astype(int)
for name, a in (("as trained", ap), ("gate forced to motion", ap_forced)):
    pol = JaxPolicy(kind, {"actor": a}, norm, gate_tau=tau, obs_clip=oc, action_clip=ac, layout=lay)
    runner = Runner(pol, [ref])
    falls, pre, early = [], [], []
    for s in starts:
        rec = runner.rollout(ref, int(s), steps)
        f = np.flatnonzero(EM.fallen(rec["root_pos"], rec["root_quat"]))
        t = int(f[0]) if len(f) else len(rec["root_pos"])
        falls.append(t)
        g = rec["gate"][:, 1 - GATE_MOTION] if rec["gate"] is not None else None
        if g is not None and t > 12:
            early.append(np.mean(g[:10])); pre.append(np.mean(g[max(0, t - 11):t - 1]))
    falls = np.asarray(falls) * 0.02
    print(f"{name}: first fall after {np.mean(falls):.2f} s mean, {np.median(falls):.2f} s median "
          f"(of {len(falls)} starts, {seconds:g} s max; {np.mean(falls >= seconds):.0%} never fell); "
          f"recovery gate weight first 10 steps {np.mean(early) if early else float('nan'):.3f}, "
          f"10 steps before the fall {np.mean(pre) if pre else float('nan'):.3f}", flush=True)
