"""The world-model learner (`learning/wm.py`): the analytic reward against the env's, the model on a
known system, backpropagation through time, the gate losses against PPO's, and an exact resume.

One tiny ``--learner wm`` trainer (embedded default motions, 8 envs) is compiled once for the
module; every test that runs the learner shares it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from pathlib import Path
import optax
import pytest

from stablemimic_jax import config as Cfg
from stablemimic_jax.envs import rewards as R
from stablemimic_jax.learning import networks as N
from stablemimic_jax.learning import wm as W
from stablemimic_jax.learning.losses import PPOBatch, gate_losses, ppo_loss

TINY_WM = ["learner=wm", "ppo.num_envs=8", "wm.collect_steps=2", "wm.buffer_size=256", "wm.min_fill=4",
           "wm.model_window=3", "wm.model_fits=2", "wm.model_batch=16", "wm.model_hidden=64,64",
           "wm.horizon=4", "wm.policy_batch=8", "wm.critic_fits=2"]
# the terms a kinematic (predicted) state gives; self_collision and power need the physics step
MODELLED = ("tracking", "recovery", "transition", "action_rate", "joint_limit", "recovery_success")


@pytest.fixture(scope="module")
def wm_tiny():
    cfg = Cfg.make_config("moe", "smoke", TINY_WM, iterations=4, clip_frames=300, checkpoint_every=2)
    return cfg, W.WMTrainer(cfg)


def test_config_checks_the_world_model_numbers():
    with pytest.raises(ValueError, match="wm.buffer_size"):
        Cfg.make_config("moe", "smoke", ["learner=wm", "wm.buffer_size=64"])
    with pytest.raises(ValueError, match="iterations_per_call"):
        Cfg.make_config("moe", "smoke", ["learner=wm", "wm.iterations_per_call=2"], iterations=3)
    with pytest.raises(ValueError, match="learner must be one of"):
        Cfg.make_config("moe", "smoke", ["learner=dreamer"])
    with pytest.raises(ValueError, match="wm.optimizer"):
        Cfg.make_config("moe", "smoke", ["learner=wm", "wm.optimizer=sgd"])
    with pytest.raises(ValueError, match="ppo.reference_skip_lead needs ppo.reference_skip"):
        Cfg.make_config("moe", "smoke", ["learner=wm", "ppo.reference_skip_lead=0.02"])
    with pytest.raises(ValueError, match="ppo.reference_skip_lead must be"):
        Cfg.make_config("moe", "smoke", ["ppo.reference_skip=true", "ppo.reference_skip_lead=-0.02"])
    for bad in ("1,2", "1,2,3,4,5,0"):
        with pytest.raises(ValueError, match="wm.model_error_floors"):
            Cfg.make_config("moe", "smoke", ["learner=wm", f"wm.model_error_floors={bad}"])
    cfg = Cfg.make_config("mlp", "smoke", TINY_WM + ["wm.model_error_floors=3e-3,5e-3,3e-3,2e-2,5e-2,5e-2"])
    assert cfg.wm.model_error_floors == (3e-3, 5e-3, 3e-3, 2e-2, 5e-2, 5e-2)
    assert Cfg.config_from_dict(Cfg.config_to_dict(cfg)) == cfg
    old = Cfg.config_to_dict(Cfg.make_config("moe", "smoke"))
    del old["learner"], old["wm"]  # a config.json from before the world-model learner
    assert Cfg.config_from_dict(old).learner == "ppo"


def test_reference_skip_lead_reaches_every_actor_built_from_a_config():
    """``ppo.reference_skip_lead``: the deployable shapes (publish, export, resume) and both
    trainers' actors carry the skip's velocity term."""
    from stablemimic_jax.learning.ppo import Trainer
    from stablemimic_jax.runs import files

    led = ["ppo.num_envs=4", "ppo.reference_skip=true", "ppo.reference_skip_lead=0.02"]
    for overrides in (led, led + ["learner=wm", "wm.buffer_size=256", "wm.min_fill=4", "wm.model_window=3"]):
        cfg = Cfg.make_config("moe", "smoke", overrides)
        assert N.has_reference_skip_lead(files._deployable_shapes(cfg)["params"]["actor"])
        nets = (W.WMTrainer if cfg.learner == "wm" else Trainer)(cfg).networks
        assert N.has_reference_skip_lead(jax.eval_shape(nets.init, jax.random.PRNGKey(0))["actor"])
    plain = Cfg.make_config("moe", "smoke", ["ppo.num_envs=4", "ppo.reference_skip=true"])
    assert not N.has_reference_skip_lead(files._deployable_shapes(plain)["params"]["actor"])


# ---------------------------------------------------------------------------------------------
def test_analytic_reward_equals_the_env_reward_per_term(wm_tiny):
    """`G1Env.successor` on the kinematics of the real successor (qpos, qvel) gives the env's own
    per-term reward (the trainer's collection: buffer states, applied actions, the env's
    ``reward_terms``); its gradient w.r.t. the action through the world model and the forward
    kinematics is finite and non-zero."""
    cfg, tr = wm_tiny
    env = tr.env
    ts = tr.init(warmup=False)
    for _ in range(2):  # regimes, timers and last actions away from their reset values
        ts, traj = tr.rollout(ts)
    items, k = ts.buffer.items, 2  # slots 2, 3 hold this collection's states; slot 4 is not written yet
    s0 = jax.tree.map(lambda x: x[k], items["state"])
    nxt = jax.tree.map(lambda x: x[k + 1], items["state"])
    action, done = items["action"][k], items["done"][k]
    real = traj.info["reward_terms"]
    live = np.flatnonzero(np.asarray(done) == 0)
    assert len(live) >= cfg.ppo.num_envs // 2
    model = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.PRNGKey(1), x.shape), ts.model)

    def analytic(c, qpos, qvel, a, key):
        s = tr.expand_state(c, key)
        data = tr.kinematic_data(s.rand, qpos, qvel)
        _, info, _, _ = env.successor(s, data, a, s.push_countdown, key, contact_terms=False)
        return info["reward_terms"]

    def kernel_reward(a, c, key):  # through a non-trivial world model; no direct action term
        qpos, qvel = tr.predict(model, ts.model_stats, c["qpos"], c["qvel"], a, tr._context(c))
        t = analytic(c, qpos, qvel, a, key)
        return t["tracking"] + t["recovery"] + t["transition"]

    @jax.jit
    def check(s0, nxt, action):
        keys = jax.random.split(jax.random.PRNGKey(3), action.shape[0])
        terms = jax.vmap(analytic)(s0, nxt["qpos"], nxt["qvel"], action, keys)
        grads = jax.vmap(jax.grad(kernel_reward))(action, s0, keys)
        return terms, grads

    got, g = check(s0, nxt, action)
    for term in MODELLED:
        np.testing.assert_allclose(np.asarray(got[term])[live], np.asarray(real[term][0])[live], atol=1e-5,
                                   err_msg=term)
    for term in set(R.TERM_NAMES) - set(MODELLED):
        assert np.all(np.asarray(got[term]) == 0.0), term
    assert float(jnp.sum(jnp.abs(got["tracking"]) + jnp.abs(got["recovery"]))) > 0.0  # the kernels carry signal
    g = np.asarray(g)[live]
    assert np.all(np.isfinite(g)) and np.all(np.linalg.norm(g, axis=-1) > 0.0)


# ---------------------------------------------------------------------------------------------
def test_world_model_fits_a_known_linear_system(wm_tiny):
    """Windows generated by a known linear velocity rule (increment = A [qvel; action]): the
    multi-step open-loop loss falls by 10x, at the first and at the last window step."""
    cfg, tr = wm_tiny
    nq, nv, nj = tr.nq, tr.nv, tr.nj
    Wn, n = 3, 64
    rng = np.random.default_rng(0)
    A = jnp.asarray(0.05 * rng.standard_normal((nv, nv + nj)), jnp.float32)
    q0 = np.zeros((n, nq), np.float32)
    q0[:, 2] = 0.75
    q0[:, 3] = 1.0
    q0[:, 7:] = 0.1 * rng.standard_normal((n, nj))
    qpos, qvel = [jnp.asarray(q0)], [jnp.asarray(0.3 * rng.standard_normal((n, nv)), jnp.float32)]
    actions = jnp.asarray(0.5 * rng.standard_normal((Wn, n, nj)), jnp.float32)
    for k in range(Wn):
        inc = jnp.concatenate([qvel[-1], actions[k]], -1) @ A.T
        qp, qv = W.integrate(qpos[-1], qvel[-1], inc, tr.env.dt)
        qpos.append(qp)
        qvel.append(qv)
    qpos, qvel = jnp.stack(qpos), jnp.stack(qvel)
    ctx = jnp.zeros((Wn, n, tr.context_dim))
    win = W.ModelWindow(qpos=qpos, qvel=qvel, action=actions, done=jnp.zeros((Wn, n)), context=ctx)
    st = N.running_statistics
    upd = lambda s, x: st.update(s, x.reshape(-1, x.shape[-1]), pmap_axis_name=None)
    stats = dict(
        features=upd(W._stats(tr.feature_dim), W.model_features(qpos[:-1], qvel[:-1], actions,
                                                                ctx)),
        increment=upd(W._stats(nv), W.velocity_increment(qpos[:-1], qvel[:-1], qvel[1:])),
        change=upd(W._stats(tr.change_dim), W.state_change(qpos[:-1], qvel[:-1], qpos[1:], qvel[1:])))
    params = tr.model_net.init(jax.random.PRNGKey(0), jnp.zeros((1, tr.feature_dim)))["params"]
    opt = optax.adam(3e-3)

    @jax.jit
    def fit(params, opt_state):
        (loss, (per_step, _, _)), g = jax.value_and_grad(tr.model_loss, has_aux=True)(params, stats, win)
        u, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, u), opt_state, loss, per_step

    opt_state = opt.init(params)
    params, opt_state, loss0, per0 = fit(params, opt_state)
    for _ in range(300):
        params, opt_state, loss, per = fit(params, opt_state)
    assert np.isfinite(float(loss))
    assert float(loss) < 0.1 * float(loss0), (float(loss0), float(loss))
    assert float(per[0]) < 0.1 * float(per0[0]) and float(per[-1]) < 0.1 * float(per0[-1])
    # the multi-step error grows along the window before training (open loop)
    assert float(per0[-1]) > float(per0[0])
    # the logs' command / recovery split: the squared errors and the live mask per window step;
    # with no done the mean error is the loss; a done on window 0's first step masks all of that
    # window (its successor is a reset) and no other's
    now, (_, err, alive) = tr.model_loss(params, stats, win)
    assert err.shape == alive.shape == (Wn, n) and np.isclose(float(jnp.mean(err)), float(now), rtol=1e-4)
    cut = win._replace(done=win.done.at[0, 0].set(1.0))
    _, (_, err_cut, alive_cut) = tr.model_loss(params, stats, cut)
    assert float(jnp.sum(alive_cut[:, 0])) == 0.0 and float(jnp.sum(alive_cut[:, 1:])) == (Wn * (n - 1))
    np.testing.assert_allclose(err_cut[:, 1:], err[:, 1:], rtol=1e-6)
    # wm.model_error_floors: a floor above every change std sets that group's scale (twice the
    # floor, a quarter of the error); floors below every std change nothing
    import copy
    floor = W.error_floor((1.0, 2.0, 3.0, 4.0, 5.0, 6.0), nj, nv)
    assert floor.shape == (tr.change_dim,) and float(floor[0]) == 1.0 and float(floor[-1]) == 6.0
    assert float(floor[6 + nj]) == 4.0 and float(floor[6 + nj + 3]) == 5.0 and float(floor[6]) == 3.0
    t = copy.copy(tr)
    losses = []
    for f in (1e3, 2e3, 1e-9):
        t.error_floor = W.error_floor((f,) * 6, nj, nv)
        losses.append(float(t.model_loss(params, stats, win)[0]))
    np.testing.assert_allclose(losses[0], 4.0 * losses[1], rtol=1e-4)
    np.testing.assert_allclose(losses[2], float(now), rtol=1e-6)
    assert losses[0] < 1e-3 * float(now)


def test_bptt_reduces_the_imagined_loss_on_a_toy_problem():
    """A policy trained by backpropagation through `integrate` (a free body with one joint driven
    by its action, soft survival weights as the learner's): the imagined loss falls 3x."""
    H, dt, target = 50, 0.02, 0.8
    policy = N.MLP((32,), 1)
    params = policy.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))["params"]

    def imagined_loss(params):
        qpos = jnp.zeros((16, 8)).at[:, 3].set(1.0).at[:, 7].set(jnp.linspace(-0.5, 0.5, 16))
        qvel = jnp.zeros((16, 7))

        def body(carry, _):
            qpos, qvel, weight = carry
            a = policy.apply({"params": params}, jnp.stack([qpos[:, 7] - target, qvel[:, 6]], -1))
            inc = jnp.zeros((16, 7)).at[:, 6].set(40.0 * a[:, 0] * dt)
            qpos, qvel = W.integrate(qpos, qvel, inc, dt)
            err = jnp.square(qpos[:, 7] - target)
            weight = weight * jax.nn.sigmoid((2.0 - err) / 0.1)  # soft survival
            return (qpos, qvel, weight), weight * err + (1.0 - weight)

        _, costs = jax.lax.scan(body, (qpos, qvel, jnp.ones(16)), None, length=H)
        return jnp.mean(costs)

    opt = optax.adam(3e-2)
    opt_state = opt.init(params)
    step = jax.jit(lambda p, o: (lambda l, g: (l, *opt.update(g, o, p)))(*jax.value_and_grad(imagined_loss)(p)))
    first = None
    for _ in range(150):
        loss, upd, opt_state = step(params, opt_state)
        params = optax.apply_updates(params, upd)
        first = float(loss) if first is None else first
    assert float(imagined_loss(params)) < first / 3.0, (first, float(imagined_loss(params)))


# ---------------------------------------------------------------------------------------------
def test_gate_losses_equal_ppos_on_the_same_batch():
    cfg = Cfg.make_config("moe", "smoke")
    lc = cfg.ppo.loss_config()
    nets = N.make_networks("moe", init_std=0.5)
    params = nets.init(jax.random.PRNGKey(0))
    norm = N.init_normalizer_params()
    T, B = 6, 4
    ks = jax.random.split(jax.random.PRNGKey(1), 4)
    regime = jax.random.randint(ks[0], (T, B), 0, 3)
    is_tr = (regime == 2).astype(jnp.float32)
    y = jnp.stack([1.0 - (regime > 0), (regime > 0) * 1.0], -1).astype(jnp.float32)
    obs = jax.random.normal(ks[1], (T, B, nets.layout.actor_size))
    batch = PPOBatch(actor_obs=obs, critic_obs=jax.random.normal(ks[2], (T, B, nets.layout.critic_size)),
                     actions=jax.random.normal(ks[3], (T, B, 29)), log_prob=jnp.zeros((T, B)),
                     mean=jnp.zeros((T, B, 29)), log_std=jnp.full((T, B, 1), -0.7), advantages=jnp.ones((T, B)),
                     value_targets=jnp.zeros((T, B)), values=jnp.zeros((T, B)), gate_target=y, regime=regime,
                     dones=(regime == 1).astype(jnp.float32), is_transition=is_tr)
    _, m = ppo_loss(params, nets, norm, batch, lc)
    _, _, aux = nets.actor_apply(params, N.normalize(obs, norm["actor"], lc.obs_clip))
    total, g = gate_losses(aux, y, regime, batch.dones, is_tr, lc)
    for k in ("gate_ce", "gate_consistency", "expert_alignment"):
        np.testing.assert_allclose(float(g[k]), float(m[k]), rtol=1e-6, err_msg=k)
    assert float(g["gate_ce"]) > 0.0
    want = lc.gate_ce_coef * m["gate_ce"] + lc.consistency_coef * m["gate_consistency"] + \
        lc.alignment_coef * m["expert_alignment"]
    np.testing.assert_allclose(float(total), float(want), rtol=1e-6)


# ---------------------------------------------------------------------------------------------
def test_wm_run_learns_logs_resumes_exactly_and_exports(wm_tiny, tmp_path):
    """``--learner wm`` through the common host loop: 4 iterations straight equal 2 + a resume of
    2 from the checkpoint, leaf by leaf (the buffer included); the metrics hold the model loss per
    window step and imagined return; the artifact resumes (buffer re-collected) and the run
    exports to ONNX unchanged."""
    from stablemimic_jax.runs.artifact import restore_artifact
    from stablemimic_jax.runs.train import train
    import io
    import csv

    cfg, tr = wm_tiny
    a = train(cfg, tmp_path / "a", trainer=tr, tensorboard=False, stream=io.StringIO())
    half = Cfg.apply_overrides(cfg, ["iterations=2"])
    train(half, tmp_path / "b", trainer=tr, tensorboard=False, stream=io.StringIO())
    b = train(cfg, tmp_path / "b", resume=tmp_path / "b", trainer=tr, tensorboard=False, stream=io.StringIO())
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y)), jax.tree_util.keystr(path)
    assert int(a.iteration) == 4 and int(a.buffer.count) == min(tr.slots, 2 * (4 + 1))

    rows = list(csv.DictReader(open(tmp_path / "a" / "metrics.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]
    last = {k: float(v) for k, v in rows[-1].items() if v not in ("", None)}
    for k in ("loss/model", "loss/policy", "loss/critic", "wm/imagined_return", "wm/imagined_survival",
              "wm/model_loss_step_1", "wm/model_loss_step_3", "wm/grad_norm_actor", "reward/tracking",
              "episode/finished", "normalizer/actor_proprio_std", "normalizer/actor_gravity_std",
              "wm/update_norm_actor", "wm/ema_gap_actor"):
        assert k in last and np.isfinite(last[k]), k
    assert last["wm/update_norm_actor"] > 0.0 and 0.0 < last["wm/ema_gap_actor"] < 1.0
    assert {"wm/model_loss_command", "wm/model_loss_recovery"} <= set(rows[-1])  # NaN when a kind drew no window
    assert last["wm/grad_norm_actor"] > 0.0 and last["wm/ready"] == 1.0
    # the EMA actor (evaluated, exported) moved from its init, towards the online actor
    ema, online = a.params["actor"], a.actor
    init = tr.init(warmup=False).params["actor"]
    d = lambda p, q: float(optax.tree.norm(jax.tree.map(lambda u, v: u - v, p, q)))
    assert 0.0 < d(ema, init) < d(online, init)

    import json
    assert json.loads((tmp_path / "a" / "artifact" / "manifest.json").read_text())["omitted"] == ["env_state", "buffer"]
    art = restore_artifact(tmp_path / "a" / "artifact", tr)
    assert int(art.buffer.count) == 0 and int(art.iteration) == 4
    assert np.array_equal(np.asarray(art.model["out"]["bias"]), np.asarray(a.model["out"]["bias"]))

    from experiments import export
    assert export.main([str(tmp_path / "a"), "--out", str(tmp_path / "p.onnx")]) == 0
    assert (tmp_path / "p.onnx").stat().st_size > 1_000_000
    # --actor online: the online actor, from the checkpoint and from the artifact alike; the EMA is the default
    from stablemimic_jax.runs.checkpoint import load_checkpoint_params
    host = lambda t: [np.asarray(x) for x in jax.tree.leaves(t)]  # noqa: E731
    for src in (tmp_path / "a", tmp_path / "a" / "artifact"):
        for which, want in (("online", a.actor), ("ema", a.params["actor"])):
            _, got, _, _ = load_checkpoint_params(src, actor=which)
            for x, y in zip(host(got), host(want)):
                assert np.array_equal(x, y), (src, which)
    assert export.main([str(tmp_path / "a"), "--actor", "online", "--out", str(tmp_path / "o.onnx")]) == 0
    assert (tmp_path / "o.onnx").read_bytes() != (tmp_path / "p.onnx").read_bytes()

    # `chunk poll --snapshots`: the artifact's actors as `evaluate --policy` folders, the same bytes
    # as the exports above, once per iteration; `chunk snapshots` brings them back in tars of one returned file each
    from experiments import chunk
    repo = Path(__file__).resolve().parents[1]
    job = {"run_dir": str(tmp_path / "a"), "code": str(repo), "site": []}
    home = tmp_path / "home"
    made = chunk.snapshot(home, job, stream=io.StringIO())
    assert [d.name for d in made] == ["it000004_ema", "it000004_online"]
    assert (made[0] / "policy.onnx").read_bytes() == (tmp_path / "p.onnx").read_bytes()
    assert (made[1] / "policy.onnx").read_bytes() == (tmp_path / "o.onnx").read_bytes()
    assert (made[0] / "policy.json").is_file() and not list((home / "snapshots").glob(".*"))
    assert chunk.snapshot(home, job, stream=io.StringIO()) == []  # nothing new
    tars, names = chunk.pack_snapshots(home, tmp_path / "out")
    assert names == ["it000004_ema", "it000004_online"] and sum(t.stat().st_size for t in tars) > 2_000_000
    assert all(t.stat().st_size <= chunk.MAX_FILE_BYTES for t in tars)


def test_freeze_motion_holds_the_deployed_motion_expert(wm_tiny):
    """``ppo.freeze=motion`` under the world-model learner: after an update the motion expert of
    both the online actor and the EMA (the deployed one) is the EMA's from before, bitwise, and
    the actor's observation statistics are unchanged; the gate and recovery expert learn."""
    import copy
    from stablemimic_jax.learning.common import frozen_mask

    cfg, tr = wm_tiny
    ts = tr.init(warmup=True)
    for _ in range(2):
        ts, traj = tr.rollout(ts)
    assert int(ts.buffer.count) >= cfg.wm.min_fill
    ts = ts.replace(actor=jax.tree.map(lambda x: x + 0.01, ts.actor))  # online != EMA, as in a resumed run
    fz = copy.copy(tr)
    fz.cfg = Cfg.apply_overrides(cfg, ["ppo.freeze=motion"])
    new, m = jax.jit(fz._update_fn)(ts, traj)
    assert float(m["wm/ready"]) == 1.0 and float(m["guard/nonfinite_update"]) == 0.0
    mask = frozen_mask(ts.actor, "motion")
    flat = lambda t: [(jax.tree_util.keystr(p), np.asarray(x)) for p, x in jax.tree_util.tree_flatten_with_path(t)[0]]
    old_ema = flat(ts.params["actor"])
    for tree in (new.actor, new.params["actor"]):
        for (name, x), (_, e), frozen in zip(flat(tree), old_ema, jax.tree.leaves(mask)):
            if frozen:
                assert np.array_equal(x, e), name
    moved = [n for (n, x), (_, e), f in zip(flat(new.params["actor"]), old_ema, jax.tree.leaves(mask))
             if not f and not np.array_equal(x, e)]
    assert any("gate" in n for n in moved) and any("recovery_expert" in n for n in moved)
    jax.tree.map(np.testing.assert_array_equal, new.normalizer["actor"], ts.normalizer["actor"])


def test_compare_learners_plots_two_runs_and_prints_the_table(tmp_path, capsys):
    """`experiments/compare_learners.py` on two metrics.csv files: the figure, one table row per
    run, the recovery success share over the window; a missing run folder is one error line."""
    import csv

    from experiments import compare_learners as CL

    for name, it_s in (("a", 2.0), ("b", 0.5)):
        d = tmp_path / name
        d.mkdir()
        with open(d / "metrics.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["iteration", "env_steps", "time/iteration_s", "episode/normalized_tracking_return",
                        "episode/length_tracking", "rollout/reward", "term/recovery_success",
                        "term/recovery_timeout"])
            for i in range(1, 11):
                w.writerow([i, 100 * i, it_s, 0.05 * i, 10 * i, 0.01, 1 if i % 2 else 0, 1, ])
    assert CL.main([str(tmp_path / "a"), str(tmp_path / "b"), "--labels", "ppo", "wm", "--window", "4",
                    "--out", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ppo") or line.startswith("| wm")]
    assert len(rows) == 2 and "| 10 | 0.3 |" in rows[0] and "| 10 | 0.1 |" in rows[1]
    assert (tmp_path / "c.png").stat().st_size > 10_000
    # last 4 rows: successes at i = 7, 9 -> 2 of 2 + 4 timeouts
    assert rows[0].split("|")[-3].strip() == f"{2 / 6:.3f}"
    assert CL.main([str(tmp_path / "nope"), "--out", str(tmp_path / "d.png")]) == 2
    assert "error:" in capsys.readouterr().err


def test_imagination_starts_balanced_by_regime(wm_tiny):
    """``wm.command_start_share``: the policy step's start states come from the command regimes
    (tracking, transition) in that share, the rest from recovery, whatever the buffer's mix; -1
    draws them as they come; a kind in short supply is filled in by the other."""
    import copy

    from stablemimic_jax.envs.regimes import RECOVERY, TRACKING, TRANSITION

    cfg, tr = wm_tiny
    slots, envs, n = 64, cfg.ppo.num_envs, cfg.wm.policy_batch * 16
    rng = np.random.default_rng(0)

    def buffer(command_share, slots=slots):
        regime = np.where(rng.uniform(size=(slots, envs)) < command_share, TRACKING, RECOVERY)
        regime[(regime == TRACKING) & (rng.uniform(size=(slots, envs)) < 0.2)] = TRANSITION
        ident = np.arange(slots * envs).reshape(slots, envs)
        return regime, W.Buffer(items={"state": {"regime": jnp.asarray(regime, jnp.int32), "id": jnp.asarray(ident)}},
                                ptr=jnp.asarray(5, jnp.int32), count=jnp.asarray(slots, jnp.int32))

    def starts(buf, share, seed=0):
        regime, b = buf
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, [f"wm.policy_batch={n}", f"wm.command_start_share={share}"])
        got = jax.jit(t._sample_starts)(b, jax.random.PRNGKey(seed))
        reg, ids = np.asarray(got["regime"]), np.asarray(got["id"])
        assert reg.shape == (n,) and np.array_equal(regime.reshape(-1)[ids], reg)  # rows stay together
        return float(np.mean(reg != RECOVERY))

    mixed = buffer(0.18)
    assert abs(starts(mixed, -1) - np.mean(mixed[0] != RECOVERY)) < 0.08
    assert starts(mixed, 0.5) == 0.5 and starts(mixed, 0.0) == 0.0 and starts(mixed, 0.25, seed=1) == 0.25
    assert starts(mixed, 1.0) == 1.0  # 8 x 0.18 n candidates of the command kind: enough
    scarce = buffer(0.05)
    assert 0.2 < starts(scarce, 1.0) < 0.6  # about 8 x 0.05 n of them: recovery fills in the rest
    t = copy.copy(tr)
    t.cfg = Cfg.apply_overrides(cfg, [f"wm.policy_batch={n}", "wm.command_start_share=0.5"])
    big = buffer(0.05, slots=2048)  # 16k states: the candidates themselves rarely repeat
    got = jax.jit(t._sample_starts)(big[1], jax.random.PRNGKey(2))
    assert 0.6 < float(np.mean(np.asarray(got["regime"])[: n // 2] != RECOVERY)) < 1.0  # ~0.8 n/2 command candidates: filled
    assert len(np.unique(np.asarray(got["id"]))) >= n - 3  # the fill-in is new states, not the other kind's picks
    with pytest.raises(ValueError, match="wm.command_start_share"):
        Cfg.validate_config(Cfg.apply_overrides(cfg, ["wm.command_start_share=1.5"]))


def test_command_starts_narrowed_by_kind(wm_tiny):
    """``wm.command_starts_from``: with share 1 every start is of the named kind (tracking regime;
    tracking regime of an episode begun by a tracking reset), none a transition or after a get-up."""
    import copy

    from stablemimic_jax.envs.regimes import RECOVERY, TRACKING, TRANSITION

    cfg, tr = wm_tiny
    slots, envs, n = 64, cfg.ppo.num_envs, cfg.wm.policy_batch * 8
    rng = np.random.default_rng(3)
    regime = rng.choice([TRACKING, TRANSITION, RECOVERY], size=(slots, envs), p=[0.6, 0.2, 0.2])
    lib = rng.integers(0, 2, size=(slots, envs))
    buf = W.Buffer(items={"state": {"regime": jnp.asarray(regime, jnp.int32), "start_library": jnp.asarray(lib, jnp.int32)}},
                   ptr=jnp.asarray(0, jnp.int32), count=jnp.asarray(slots, jnp.int32))
    got = {}
    for kind in ("command", "tracking", "tracking_reset"):
        for share in (1.0, 0.5):
            t = copy.copy(tr)
            t.cfg = Cfg.apply_overrides(cfg, [f"wm.policy_batch={n}", f"wm.command_start_share={share}",
                                              f"wm.command_starts_from={kind}"])
            s = jax.jit(t._sample_starts)(buf, jax.random.PRNGKey(0))
            got[kind, share] = (np.asarray(s["regime"]), np.asarray(s["start_library"]))
    reg, _ = got["command", 1.0]
    assert np.all(reg != RECOVERY) and np.any(reg == TRANSITION)
    reg, _ = got["tracking", 1.0]
    assert np.all(reg == TRACKING)
    reg, lib = got["tracking_reset", 1.0]
    assert np.all(reg == TRACKING) and np.all(lib == 0)
    for kind in ("command", "tracking", "tracking_reset"):  # share 0.5: the other half is recovery states only
        assert np.all(got[kind, 0.5][0][n // 2:] == RECOVERY), kind
    assert np.all(got["command", 0.5][0][: n // 2] != RECOVERY)
    assert np.all(got["tracking", 0.5][0][: n // 2] == TRACKING)
    reg, lib = got["tracking_reset", 0.5]
    assert np.all(reg[: n // 2] == TRACKING) and np.all(lib[: n // 2] == 0)
    with pytest.raises(ValueError, match="wm.command_starts_from"):
        Cfg.validate_config(Cfg.apply_overrides(cfg, ["wm.command_starts_from=dance"]))
    with pytest.raises(ValueError, match="wm.command_starts_from=tracking narrows"):
        Cfg.validate_config(Cfg.apply_overrides(cfg, ["wm.command_starts_from=tracking", "wm.command_start_share=-1"]))


def test_model_windows_balanced_by_regime(wm_tiny):
    """``wm.command_model_share``: the world model's windows start in a command regime in that
    share (the window's first state), the rest in recovery; each window is still model_window + 1 consecutive
    slots of one env; -1 draws them as they come."""
    import copy

    from stablemimic_jax.envs.regimes import RECOVERY, TRACKING

    cfg, tr = wm_tiny
    slots, envs, n, win_len = 96, cfg.ppo.num_envs, 128, cfg.wm.model_window
    rng = np.random.default_rng(1)
    regime = np.where(rng.uniform(size=(slots, envs)) < 0.15, TRACKING, RECOVERY)
    ident = np.arange(slots * envs, dtype=np.float32).reshape(slots, envs)
    qpos = np.zeros((slots, envs, 3), np.float32)
    qpos[..., 0] = ident
    buf = W.Buffer(items={"state": {"regime": jnp.asarray(regime, jnp.int32), "qpos": jnp.asarray(qpos),
                                    "qvel": jnp.asarray(qpos), "rand": jnp.zeros((slots, envs, 1))},
                          "action": jnp.zeros((slots, envs, 2)), "done": jnp.zeros((slots, envs))},
                   ptr=jnp.asarray(7, jnp.int32), count=jnp.asarray(slots, jnp.int32))

    def first_regimes(share, seed=0):
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, [f"wm.model_batch={n}", f"wm.command_model_share={share}"])
        t._context = lambda s: jnp.zeros((6,))
        win = jax.jit(t._sample_windows)(buf, jax.random.PRNGKey(seed))
        ids = np.asarray(win.qpos[..., 0]).astype(int)  # (W+1, n)
        assert ids.shape == (win_len + 1, n)
        slot, env = ids // envs, ids % envs
        assert np.all(env == env[0]) and np.all((slot - slot[0]) % slots == np.arange(win_len + 1)[:, None])
        return float(np.mean(regime.reshape(-1)[ids[0]] != RECOVERY))

    assert abs(first_regimes(-1) - 0.15) < 0.1
    assert first_regimes(0.5) == 0.5 and first_regimes(0.0) == 0.0 and first_regimes(0.25, seed=3) == 0.25
    with pytest.raises(ValueError, match="wm.command_model_share"):
        Cfg.validate_config(Cfg.apply_overrides(cfg, ["wm.command_model_share=-0.5"]))


def test_expert_credit_by_regime_routes_each_experts_gradient():
    """``wm.expert_credit="regime"``: the same mean as the actor's blend, but the motion expert's
    gradient only from command-regime states and the recovery expert's only from recovery ones;
    the gate keeps its gradient."""
    rng = np.random.default_rng(0)
    w = jax.nn.softmax(jnp.asarray(rng.normal(size=(6, 2)), jnp.float32))
    mu = jnp.asarray(rng.normal(size=(6, 2, N.ACTION)), jnp.float32)
    motion = jnp.asarray([1, 1, 0, 0, 1, 0], jnp.float32)
    blend = w[:, :1] * mu[:, 0] + w[:, 1:] * mu[:, 1]
    np.testing.assert_array_equal(np.asarray(W.credit_by_regime(w, mu, motion)), np.asarray(blend))
    g_mu, g_w = jax.grad(lambda m, g: jnp.sum(W.credit_by_regime(g, m, motion)), argnums=(0, 1))(mu, w)
    g_mu, g_w = np.asarray(g_mu), np.asarray(g_w)
    m = np.asarray(motion, bool)
    assert np.all(g_mu[m, 1] == 0) and np.all(g_mu[~m, 0] == 0)
    np.testing.assert_allclose(g_mu[m, 0], np.broadcast_to(np.asarray(w)[m, :1], g_mu[m, 0].shape), rtol=1e-6)
    np.testing.assert_allclose(g_mu[~m, 1], np.broadcast_to(np.asarray(w)[~m, 1:], g_mu[~m, 1].shape), rtol=1e-6)
    np.testing.assert_allclose(g_w, np.asarray(jnp.sum(mu, -1)), rtol=1e-5)  # the gate: both experts
    with pytest.raises(ValueError, match="wm.expert_credit"):
        Cfg.validate_config(Cfg.make_config("moe", "smoke", ["learner=wm", "wm.expert_credit=gate"]))
    with pytest.raises(ValueError, match="wm.expert_credit=regime routes"):
        Cfg.validate_config(Cfg.make_config("mlp", "smoke", ["learner=wm", "wm.expert_credit=regime"]))


def test_critic_fit_on_command_starts_only(wm_tiny):
    """``wm.critic_from=command``: the critic is fit only on the rollouts imagined from command
    starts; rollouts all from recovery starts leave it as it was, all from command starts fit it as
    ``all`` does."""
    import copy

    cfg, tr = wm_tiny
    ts = tr.init(warmup=False)
    H, B, C = cfg.wm.horizon, cfg.wm.policy_batch, tr.env.layout.critic_size
    rng = np.random.default_rng(0)
    f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
    traj = dict(reward=f(H, B), soft=jnp.ones((H, B)), hard_end=jnp.zeros((H, B)), timeout=jnp.zeros((H, B)),
                next_value=f(H, B), critic_obs=f(H, B, C), weight=jnp.ones((H, B)))

    def fitted(critic_from, command):
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, [f"wm.critic_from={critic_from}"])
        critic, _, m = jax.jit(t._fit_critic)(ts, dict(traj, start_command=jnp.full((B,), command)),
                                              jax.random.PRNGKey(0))
        return jax.tree.leaves(critic), float(m["loss"][0])

    before = jax.tree.leaves(ts.params["critic"])
    moved = lambda leaves: any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(leaves, before))
    rec_only, loss = fitted("command", 0.0)
    assert not moved(rec_only) and loss == 0.0
    assert moved(fitted("all", 0.0)[0])
    for a, b in zip(fitted("command", 1.0)[0], fitted("all", 1.0)[0]):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="wm.critic_from"):
        Cfg.validate_config(Cfg.apply_overrides(cfg, ["wm.critic_from=recovery"]))


def test_recovery_objective_weight_scales_the_recovery_starts_returns(wm_tiny):
    """``wm.recovery_objective_weight``: the policy objective is minus the mean of each start's
    imagined return, a recovery start's times the weight (0: tracking starts alone set it)."""
    import copy

    from stablemimic_jax.envs.regimes import RECOVERY, TRACKING

    cfg, tr = wm_tiny
    ts = tr.init(warmup=False)
    starts = jax.tree.map(lambda x: x[: cfg.wm.policy_batch], W.compact_state(ts.env_state))
    command = np.arange(cfg.wm.policy_batch) % 2 == 0
    starts["regime"] = jnp.where(jnp.asarray(command), TRACKING, RECOVERY).astype(jnp.int32)
    for weight in (0.0, 1.0):
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, [f"wm.recovery_objective_weight={weight}"])
        _, aux = jax.jit(t.imagine)(ts.actor, ts.params, ts.model, ts, starts, jax.random.PRNGKey(1))
        ret = np.asarray(aux["ret"])
        assert np.all(np.isfinite(ret)) and np.any(ret[~command] != 0.0)
        want = -np.mean(np.where(command, 1.0, weight) * ret) / cfg.wm.horizon
        np.testing.assert_allclose(float(aux["objective"]), want, rtol=1e-5, atol=1e-7)
    for bad in ("-1", "nan"):
        with pytest.raises(ValueError, match="wm.recovery_objective_weight"):
            Cfg.validate_config(Cfg.apply_overrides(cfg, [f"wm.recovery_objective_weight={bad}"]))


def test_gate_losses_hold_the_imagined_states_fixed_unless_asked(wm_tiny):
    """``wm.gate_loss_states``: with every start a recovery one at zero return weight the policy
    loss is the gate losses alone. "fixed" (default): their gradient is that of PPO's gate losses
    on the imagined observations held fixed; "imagined": the same loss value, but its gradient
    also runs back through the world model into the earlier actions, so it differs. A config.json
    from before the field keeps "imagined"."""
    import copy

    from stablemimic_jax.envs.regimes import RECOVERY

    cfg, tr = wm_tiny
    ts = tr.init(warmup=False)
    starts = jax.tree.map(lambda x: x[: cfg.wm.policy_batch], W.compact_state(ts.env_state))
    starts["regime"] = jnp.full_like(starts["regime"], RECOVERY)
    key = jax.random.PRNGKey(3)
    out = {}
    for mode in ("fixed", "imagined"):
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, ["wm.recovery_objective_weight=0", f"wm.gate_loss_states={mode}"])
        (loss, aux), g = jax.jit(jax.value_and_grad(t.imagine, has_aux=True))(
            ts.actor, ts.params, ts.model, ts, starts, key)
        assert float(aux["objective"]) == 0.0 and float(loss) > 0.0
        out[mode] = (float(loss), g, aux["traj"])
    traj = out["fixed"][2]
    assert "obs" in traj and "obs" not in out["imagined"][2]
    ends = jnp.maximum(traj["hard_end"], traj["timeout"])

    def ppo_style(actor):  # the gate losses of the actor re-applied to the observations as data
        _, a = jax.vmap(lambda o: tr._policy_mean(actor, ts.normalizer, o))(traj["obs"])
        return gate_losses({k: a[k] for k in W.GATE_AUX}, traj["gate_target"], traj["regime"], ends,
                           traj["is_transition"], tr.loss_config)[0]

    want = jax.jit(jax.grad(ppo_style))(ts.actor)
    np.testing.assert_allclose(out["fixed"][0], out["imagined"][0], rtol=1e-5)
    np.testing.assert_allclose(out["fixed"][0], float(ppo_style(ts.actor)), rtol=1e-5)
    flat = lambda tree: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])
    np.testing.assert_allclose(flat(out["fixed"][1]), flat(want), rtol=1e-4, atol=1e-8)
    diff = np.abs(flat(out["imagined"][1]) - flat(want)).max()
    assert diff > 1e-4 * np.abs(flat(want)).max()  # the path through the dynamics is there
    d = Cfg.config_to_dict(cfg)
    del d["wm"]["gate_loss_states"]
    assert Cfg.config_from_dict(d).wm.gate_loss_states == "imagined"
    assert Cfg.config_from_dict(Cfg.config_to_dict(cfg)).wm.gate_loss_states == "fixed"
    with pytest.raises(ValueError, match="wm.gate_loss_states"):
        Cfg.validate_config(Cfg.apply_overrides(cfg, ["wm.gate_loss_states=both"]))


def test_policy_optimizer_clips_elementwise_and_imagination_noise_is_its_own(wm_tiny):
    """XMimic's policy optimizer: the global-norm clip, then ``wm.policy_clip_value`` elementwise,
    then Adam with ``wm.policy_b2``; ``wm.imagine_noise`` sets the imagined actions' noise apart from
    the collection's (0: the first imagined action is the policy mean, whatever the key)."""
    import copy

    g = {"w": jnp.asarray([3.0, -0.05, 0.5])}
    params = {"w": jnp.zeros(3)}
    for opt in (W.make_optimizer(1.0, 1.0), W.make_optimizer(1.0, 1.0, "adam", 0.95, 0.1),
                W.make_optimizer(1.0, 1.0, "muon", 0.95, 0.1)):
        upd, _ = opt.update(g, opt.init(params), params)
        assert np.all(np.isfinite(np.asarray(upd["w"])))
    # two steps of the clipped optimizer are Adam's steps on the clipped gradients
    gs = [{"w": jnp.asarray([3.0, -0.05, 0.5])}, {"w": jnp.asarray([0.5, 0.05, -3.0])}]
    opt, ref = W.make_optimizer(1.0, 100.0, "adam", 0.999, 0.1), optax.adam(1.0)
    st, st_ref = opt.init(params), ref.init(params)
    for gi in gs:
        upd, st = opt.update(gi, st, params)
        want, st_ref = ref.update(jax.tree.map(lambda x: jnp.clip(x, -0.1, 0.1), gi), st_ref, params)
        np.testing.assert_allclose(np.asarray(upd["w"]), np.asarray(want["w"]), rtol=1e-6)
    unclipped = W.make_optimizer(1.0, 100.0)
    st = unclipped.init(params)
    for gi in gs:
        plain, st = unclipped.update(gi, st, params)
    assert not np.allclose(np.asarray(plain["w"]), np.asarray(upd["w"]))
    # Adam's second update differs between b2 = 0.999 and 0.95 on a changed gradient
    outs = []
    for b2 in (0.999, 0.95):
        opt = W.make_optimizer(1.0, 100.0, "adam", b2)
        st = opt.init(params)
        _, st = opt.update(g, st, params)
        upd, _ = opt.update({"w": g["w"] * 0.1}, st, params)
        outs.append(np.asarray(upd["w"]))
    assert not np.allclose(outs[0], outs[1])

    cfg, tr = wm_tiny
    ts = tr.init(warmup=False)
    starts = jax.tree.map(lambda x: x[: cfg.wm.policy_batch], W.compact_state(ts.env_state))
    rate = {}  # the first imagined step's action-rate term: a function of the imagined action alone
    for noise in ("0", "-1"):
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, [f"wm.imagine_noise={noise}"])
        imagine = jax.jit(t.imagine)
        rate[noise] = [np.asarray(imagine(ts.actor, ts.params, ts.model, ts, starts, jax.random.PRNGKey(k))[1]
                                  ["traj"]["terms"]["action_rate"][0]) for k in (1, 2)]
    np.testing.assert_allclose(rate["0"][0], rate["0"][1], rtol=1e-6)
    assert not np.allclose(rate["-1"][0], rate["-1"][1])
    assert W.WMTrainer.imagine_noise_of(cfg) == cfg.wm.action_noise
    for bad in ("wm.imagine_noise=-0.5", "wm.policy_b2=1", "wm.policy_clip_value=-1"):
        with pytest.raises(ValueError, match=bad.split("=")[0]):
            Cfg.validate_config(Cfg.apply_overrides(cfg, [bad]))


def test_ablation_table_means_per_iteration_window(tmp_path, capsys):
    """``experiments.ablation_table``: per run the metric's mean over each iteration window (NaN
    rows skipped, ``-`` for an empty window) and the median of another metric, from plain and
    gzip CSVs; a file that is not a metrics CSV is one ``error:`` line."""
    import csv
    import gzip

    from experiments import ablation_table as AT

    rows = [dict(iteration=i, **{"episode/length_tracking": ("nan" if i == 2 else i), "g": 10 * i}) for i in range(1, 7)]
    with gzip.open(tmp_path / "a_metrics.csv.gz", "wt", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with open(tmp_path / "b.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows[:3])
    assert AT.main([str(tmp_path / "a_metrics.csv.gz"), str(tmp_path / "b.csv"), "--window", "3", "--windows", "3",
                    "--median", "g", "--out", str(tmp_path / "c.png")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2] == "| a | 6 | 2, 5, - | 35 |"  # (1 + 3) / 2, (4 + 5 + 6) / 3; median of 10..60
    assert lines[3] == "| b | 3 | 2, -, - | 20 |"
    assert (tmp_path / "c.png").stat().st_size > 10_000
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    (tmp_path / "y.csv.gz").write_text("not gzip")
    for bad in ("x.csv", "y.csv.gz", "none.csv"):
        assert AT.main([str(tmp_path / "a_metrics.csv.gz"), str(tmp_path / bad)]) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.startswith("error: ") and bad in err and len(err.splitlines()) == 1, err


def test_bptt_clip_bounds_each_trajectorys_cotangent(wm_tiny, monkeypatch):
    """``wm.bptt_clip_ratio``: backward, each row's cotangent (its float leaves together) is scaled
    to at most ratio x the batch median of the non-zero row norms; rows below keep theirs exactly,
    integer leaves pass, 0 is off; wired into the imagined rollout (the policy gradient changes)."""
    import copy

    x = jnp.asarray([[1.0, 0.0], [0.0, 2.0], [3.0, 0.0], [0.0, 0.0], [100.0, 0.0]])  # row 4: the outlier
    y = jnp.asarray([0.0, 0.0, 0.0, 0.0, 100.0])   # its second leaf: the row norm is over both

    def grad(ratio):
        def loss(xy):  # the integer leaf rides in the tree, as the imagined state's regime does
            t = W.clip_trajectory_cotangents({"x": xy[0], "y": xy[1], "regime": jnp.arange(5)}, ratio)
            return jnp.sum(t["x"] ** 2) / 2 + jnp.sum(t["y"] ** 2) / 2 + jnp.sum(t["regime"]) * 0.0
        return jax.grad(loss)((x, y))

    gx, gy = grad(0.0)
    np.testing.assert_array_equal(np.asarray(gx), np.asarray(x))  # off: the plain gradient
    gx, gy = grad(2.0)
    rows = np.concatenate([np.asarray(gx), np.asarray(gy)[:, None]], axis=1)
    plain = np.linalg.norm(np.concatenate([np.asarray(x), np.asarray(y)[:, None]], axis=1), axis=1)
    med = np.median(plain[plain > 0])  # of rows 0, 1, 2, 4 (row 3 is zero and left out)
    np.testing.assert_array_equal(rows[:4], np.concatenate([np.asarray(x), np.asarray(y)[:, None]], axis=1)[:4])
    np.testing.assert_allclose(np.linalg.norm(rows[4]), 2.0 * med, rtol=1e-6)  # the outlier: capped
    np.testing.assert_allclose(rows[4] / np.linalg.norm(rows[4]), [2 ** -0.5, 0.0, 2 ** -0.5], rtol=1e-6)
    with pytest.raises(ValueError, match="wm.bptt_clip_ratio"):
        Cfg.validate_config(Cfg.apply_overrides(wm_tiny[0], ["wm.bptt_clip_ratio=0.5"]))

    cfg, tr = wm_tiny
    ts = tr.init(warmup=False)
    starts = jax.tree.map(lambda a: a[: cfg.wm.policy_batch], W.compact_state(ts.env_state))
    seen = []  # wired into every imagined step, on the state (traced once, not compiled)
    real = W.clip_trajectory_cotangents

    def spy(tree, ratio):
        seen.append((ratio, sorted(tree.keys()) if isinstance(tree, dict) else type(tree).__name__))
        return real(tree, ratio)
    monkeypatch.setattr(W, "clip_trajectory_cotangents", spy)
    t = copy.copy(tr)
    t.cfg = Cfg.apply_overrides(cfg, ["wm.bptt_clip_ratio=4"])
    jax.eval_shape(lambda a: t.imagine(a, ts.params, ts.model, ts, starts, jax.random.PRNGKey(3))[0], ts.actor)
    assert len(seen) == 1 and seen[0][0] == 4.0, seen  # the scan's body, traced once
    assert seen[0][1] == type(ts.env_state).__name__, seen


def test_gate_credit_labels_holds_the_gate_out_of_the_return(wm_tiny):
    """``wm.gate_credit="labels"``: with the gate losses off, the policy loss gives the gate no
    gradient at all, while the experts' gradients are those of the default ("return"), which does
    move the gate; the loss is the same."""
    import copy

    cfg, tr = wm_tiny
    ts = tr.init(warmup=False)
    starts = jax.tree.map(lambda x: x[: cfg.wm.policy_batch], W.compact_state(ts.env_state))
    key = jax.random.PRNGKey(5)
    out = {}
    for mode in ("return", "labels"):
        t = copy.copy(tr)
        t.cfg = Cfg.apply_overrides(cfg, ["ppo.gate_ce_coef=0", "ppo.consistency_coef=0", "ppo.alignment_coef=0",
                                          f"wm.gate_credit={mode}"])
        t.loss_config = t.cfg.ppo.loss_config()  # the gate losses' coefficients, read at init
        loss, g = jax.jit(jax.value_and_grad(lambda a: t.imagine(a, ts.params, ts.model, ts, starts, key)[0]))(ts.actor)
        out[mode] = (float(loss), jax.tree_util.tree_flatten_with_path(g)[0])
    is_gate = lambda path: "gate" in jax.tree_util.keystr(path)
    assert any(is_gate(p) for p, _ in out["labels"][1]) and any(not is_gate(p) for p, _ in out["labels"][1])
    np.testing.assert_allclose(out["labels"][0], out["return"][0], rtol=1e-6)
    for (p, gl), (_, gr) in zip(out["labels"][1], out["return"][1]):
        if is_gate(p):
            assert np.all(np.asarray(gl) == 0.0), jax.tree_util.keystr(p)
        else:
            np.testing.assert_allclose(np.asarray(gl), np.asarray(gr), rtol=1e-6, atol=1e-12)
    assert max(np.abs(np.asarray(gr)).max() for p, gr in out["return"][1] if is_gate(p)) > 0.0
    with pytest.raises(ValueError, match="wm.gate_credit"):
        Cfg.validate_config(Cfg.make_config("moe", "smoke", ["learner=wm", "wm.gate_credit=none"]))
    with pytest.raises(ValueError, match="wm.gate_credit=labels holds"):
        Cfg.validate_config(Cfg.make_config("mlp", "smoke", ["learner=wm", "wm.gate_credit=labels"]))
    with pytest.raises(ValueError, match="wm.gate_loss_states=fixed"):
        Cfg.validate_config(Cfg.make_config("moe", "smoke", ["learner=wm", "wm.gate_credit=labels",
                                                             "wm.gate_loss_states=imagined"]))
    d = Cfg.config_to_dict(cfg)
    del d["wm"]["gate_credit"]
    assert Cfg.config_from_dict(d).wm.gate_credit == "return"  # a run from before the field
