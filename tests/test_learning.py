"""The objective learns: reward table and units, no learn-to-fall, PPO scaling, sampler credit.

These are the CPU checks of the issue "Make `moe` learn"; the learning curve itself is measured on
the GPU (README "Measured").
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from stablemimic_jax.robots import g1
from stablemimic_jax.envs import rewards as R
from stablemimic_jax.learning import networks as N
from stablemimic_jax.config import RewardConfig
from stablemimic_jax.envs.env import RECOVERY, TERMINATION_CAUSES, TRACKING
from stablemimic_jax.learning.losses import PPOBatch, ppo_loss
from stablemimic_jax.envs.sampler import BinTable, SamplerState, update_from_rollout
from stablemimic_jax.config import PPOConfig, TrainConfig, make_config
from stablemimic_jax import config as Cfg
from stablemimic_jax.learning.ppo import clip_each_network


# ------------------------------------------------------------------------------ reward table
def _ctx(**kw):
    z = jnp.zeros(29)
    base = dict(regime=jnp.int32(TRACKING), alpha=jnp.float32(0.0), k_cmd=jnp.float32(4.0), k_get=jnp.float32(3.0),
                action=z, last_action=z, joint_pos=z, soft_lo=z - 1.0, soft_hi=z + 1.0,
                self_contacts=jnp.float32(0.0), joint_power=jnp.float32(0.0), recovered=jnp.bool_(False))
    base.update(kw)
    return R.RewardContext(**base)


def test_reward_table_names_weights_and_dt():
    rc = RewardConfig()
    table = R.reward_terms(rc)
    assert tuple(t.name for t in table) == R.TERM_NAMES
    assert len(set(R.TERM_NAMES)) == len(R.TERM_NAMES)
    w = {t.name: t.weight for t in table}
    # BeyondMimic's per-second weights where the paper is silent; the paper's lambda ratio.
    assert w["action_rate"] == -0.1 and w["joint_limit"] == -10.0 and w["self_collision"] == -0.1
    assert w["recovery"] == pytest.approx(2.5 * w["tracking"])
    ctx = _ctx(action=jnp.full(29, 0.5), joint_pos=jnp.full(29, 1.2), self_contacts=jnp.float32(2.0))
    total, terms = R.compute(ctx, rc, 0.02)
    assert set(terms) == set(R.TERM_NAMES)
    assert float(total) == pytest.approx(sum(float(v) for v in terms.values()), rel=1e-6)
    assert float(terms["tracking"]) == pytest.approx(0.02 * 1.0 * 4.0)
    assert float(terms["recovery"]) == 0.0 and float(terms["transition"]) == 0.0
    assert float(terms["action_rate"]) == pytest.approx(0.02 * -0.1 * 29 * 0.25, rel=1e-5)
    assert float(terms["joint_limit"]) == pytest.approx(0.02 * -10.0 * 29 * 0.2, rel=1e-4)
    assert float(terms["self_collision"]) == pytest.approx(0.02 * -0.1 * 2.0)
    # The literal reading sums the weights unscaled: 50x at dt = 0.02.
    total_step, _ = R.compute(ctx, dataclasses.replace(rc, weight_units="per_step"), 0.02)
    assert float(total_step) == pytest.approx(50.0 * float(total), rel=1e-5)
    with pytest.raises(ValueError, match="weight_units"):
        R.compute(ctx, dataclasses.replace(rc, weight_units="per_minute"), 0.02)


def test_task_terms_only_in_their_regime():
    rc = RewardConfig()
    for regime, live in ((TRACKING, "tracking"), (RECOVERY, "recovery"), (2, "transition")):
        _, terms = R.compute(_ctx(regime=jnp.int32(regime), alpha=jnp.float32(0.5)), rc, 0.02)
        for name in R.TASK_TERMS:
            assert (float(terms[name]) != 0.0) == (name == live), (regime, name)
    _, terms = R.compute(_ctx(regime=jnp.int32(2), alpha=jnp.float32(0.5)), rc, 0.02)
    assert float(terms["transition"]) == pytest.approx(0.02 * 0.5 * 4.0)


def test_env_step_logs_every_term_and_cause(env_batch):
    eb = env_batch
    nxt = eb.step(eb.state0, jnp.zeros((4, 29)), eb.sampler)
    info = nxt.info
    assert set(info["reward_terms"]) == set(R.TERM_NAMES)
    assert set(info["termination"]) == set(TERMINATION_CAUSES)
    total = sum(info["reward_terms"][n] for n in R.TERM_NAMES)
    np.testing.assert_allclose(np.asarray(total), np.asarray(nxt.reward), rtol=1e-5, atol=1e-6)
    # tracking failure causes imply a tracking failure; the flags agree with `failed`
    any_track = sum(info["termination"][c].astype(jnp.int32) for c in TERMINATION_CAUSES if c.startswith("tracking"))
    np.testing.assert_array_equal(np.asarray(any_track > 0), np.asarray(info["tracking_failed"]))


# ------------------------------------------------------------------------------ no learn-to-fall
def _reference_pd_rollout(eb, state, seconds: float, std: float, seed: int):
    """Drive every env with its active reference's own joint targets + N(0, std) action noise."""
    env = eb.env

    @jax.jit
    def ref_action(s, key):
        def one(st):
            cmd = env._cmd_ref(st.cmd_clip, jnp.minimum(st.cmd_frame + 1, env.cmd.lengths[st.cmd_clip] - 1),
                               st.align_xy)
            get = env._get_ref(st.get_clip, jnp.minimum(st.get_frame + 1, env.get.lengths[st.get_clip] - 1))
            q = jnp.where(st.regime == RECOVERY, get["joint_pos"], cmd["joint_pos"])
            return (q - env.default_pos) / env.action_scale
        a = jax.vmap(one)(s)
        return a + std * jax.random.normal(key, a.shape)

    rewards, alive, start = [], [], np.asarray(state.regime)
    live = np.ones(start.shape, bool)
    key = jax.random.PRNGKey(seed)
    for _ in range(int(round(seconds / env.dt))):
        key, k = jax.random.split(key)
        state = eb.step(state, ref_action(state, k), eb.sampler)
        rewards.append(np.asarray(state.reward))
        alive.append(live.copy())
        live &= ~np.asarray(state.done, bool)
    return start, np.array(rewards), np.array(alive)


def test_competent_noisy_policy_earns_positive_reward(env_batch):
    """A competent but noisy policy (the reference's PD targets + N(0, init_std) noise) must earn
    a positive mean reward over 1 s in tracking and in recovery: a failure (which ends the episode
    with no further reward) is then never better than going on. See README, "No learn-to-fall"."""
    eb = env_batch
    std = PPOConfig().init_std
    per_regime = {TRACKING: [], RECOVERY: []}
    for k in range(40):
        state = eb.reset(jax.random.split(jax.random.PRNGKey(100 + k), 4), eb.sampler)
        start, rew, alive = _reference_pd_rollout(eb, state, 1.0, std, seed=k)
        for e in range(4):
            if int(start[e]) in per_regime and alive[:, e].sum() > 0:
                per_regime[int(start[e])].append(float(rew[alive[:, e], e].mean()))
        if min(len(v) for v in per_regime.values()) >= 2:
            break
    for regime, vals in per_regime.items():
        assert len(vals) >= 2, f"not enough episodes of regime {regime}"
        assert np.mean(vals) > 0.0, (regime, vals)


def test_init_std_arithmetic():
    """The action-rate term of a policy with std s is -0.1 x 2 x 29 s^2 per second: below the
    tracking kernel's maximum (5 per second) at the default init_std, above it at 1.0."""
    rc, kc = RewardConfig(), RewardConfig().kernel
    rate = lambda s: -rc.action_rate * 2 * 29 * s ** 2
    assert rate(PPOConfig().init_std) < 0.5 * rc.lambda_cmd * kc.total_weight
    assert rate(1.0) > rc.lambda_cmd * kc.total_weight


# ------------------------------------------------------------------------------ PPO scaling
def test_separate_gradient_clipping():
    grads = {"actor": {"w": jnp.full(4, 0.1)}, "critic": {"w": jnp.full(4, 100.0)}}
    sep = clip_each_network(1.0)
    out, _ = sep.update(grads, sep.init(grads))
    assert float(optax.tree.norm(out["actor"])) == pytest.approx(0.2, rel=1e-5)  # untouched
    assert float(optax.tree.norm(out["critic"])) == pytest.approx(1.0, rel=1e-5)
    glob = optax.clip_by_global_norm(1.0)
    out_g, _ = glob.update(grads, glob.init(grads))
    assert float(optax.tree.norm(out_g["actor"])) < 0.01  # the critic starves the actor


def test_policy_output_layers_start_small():
    nets = N.make_networks("moe", init_std=0.5)
    params = nets.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (256, N.ACTOR_OBS))
    mean, log_std, aux = nets.actor_apply(params, obs)
    assert float(jnp.max(jnp.abs(mean))) < 0.1
    np.testing.assert_allclose(np.asarray(aux["gate_weights"]), 0.5, atol=0.02)
    assert float(jnp.exp(log_std)) == pytest.approx(0.5)
    mlp = N.make_networks("mlp")
    m2, _, _ = mlp.actor_apply(mlp.init(jax.random.PRNGKey(0)), obs)
    assert float(jnp.max(jnp.abs(m2))) < 0.1


def test_sampler_credits_the_failing_bin():
    cmd = BinTable.build([0], [200], 50)     # 4 bins
    get = BinTable.build([0, 100], [100, 100], 50)  # 4 bins
    st = SamplerState.init(cmd, get)
    # one episode started in command bin 0 and failed while in bin 3; a recovery in get bin 1
    lib = jnp.array([[0, 0], [0, 1], [0, 1]])
    b = jnp.array([[0, 2], [3, 1], [3, 1]])
    failed = jnp.array([[False, False], [False, False], [True, True]])
    new = update_from_rollout(st, dict(sampler_library=lib, sampler_bin=b, failed=failed), ema=1.0)
    np.testing.assert_allclose(np.asarray(new.cmd_failure), [0.0, 0.0, 0.0, 0.5])  # 1 failure / 2 steps in bin 3
    np.testing.assert_allclose(np.asarray(new.get_failure), [0.0, 0.5, 0.0, 0.0])


def test_env_reports_the_bin_of_the_current_frame(env_batch):
    eb = env_batch
    nxt = eb.step(eb.state0, jnp.zeros((4, 29)), eb.sampler)
    env, s0, info = eb.env, eb.state0, nxt.info
    for e in range(4):
        if bool(nxt.done[e]):
            continue
        if int(s0.regime[e]) == RECOVERY:
            g = int(env.get.offsets[int(s0.get_clip[e])]) + int(s0.get_frame[e]) + 1
            want, lib = int(env.get_bins.frame_bin[g]), 1
        else:
            g = int(env.cmd.offsets[int(s0.cmd_clip[e])]) + int(s0.cmd_frame[e]) + 1
            want, lib = int(env.cmd_bins.frame_bin[g]), 0
        assert int(info["sampler_bin"][e]) == want and int(info["sampler_library"][e]) == lib


# ------------------------------------------------------------------------------ readings
def test_readings_are_one_set_away():
    d = PPOConfig().loss_config()
    assert d.transition_ce_weight == 4.0 and d.alignment_coef == 0.01 and d.entropy_reduction == "mean"
    lit = make_config("moe", "smoke", overrides=["ppo.transition_coef_on=alignment"]).ppo.loss_config()
    assert lit.transition_ce_weight == 1.0 and lit.alignment_coef == 4.0
    assert make_config("moe", "smoke", overrides=["ppo.entropy_reduction=sum"]).ppo.entropy_reduction == "sum"
    with pytest.raises(ValueError, match="transition_coef_on"):
        make_config("moe", "smoke", overrides=["ppo.transition_coef_on=both"])


def test_transition_samples_weigh_more_in_gate_ce():
    from stablemimic_jax.learning.losses import gate_cross_entropy
    logits = jnp.zeros((2, 3, 2))
    target = jnp.tile(jnp.array([1.0, 0.0]), (2, 3, 1))
    w = jnp.array([[1.0, 4.0, 1.0], [1.0, 1.0, 1.0]])
    base = float(gate_cross_entropy(logits, target))
    assert float(gate_cross_entropy(logits, target, w)) == pytest.approx(base * 9.0 / 6.0, rel=1e-6)


# ------------------------------------------------------------------------------ trainer-level checks
@pytest.fixture(scope="module")
def small_trainer(tiny):
    """The session's tiny trainer (conftest; test_train shares its compile) and a fresh state."""
    _, tr = tiny
    ts = tr.init()
    return tr, ts


def test_normalizer_is_warm_before_the_first_update(small_trainer):
    tr, ts = small_trainer
    p = tr.cfg.ppo
    assert int(ts.normalizer["actor"].count.to_numpy()) == p.num_envs * p.rollout_steps
    assert int(ts.normalizer["critic"].count.to_numpy()) == p.num_envs * p.rollout_steps
    assert int(ts.iteration) == 0


def test_first_minibatch_kl_is_zero_and_grows_with_lr(small_trainer):
    tr, ts0 = small_trainer
    ts = jax.tree.map(jnp.copy, ts0)
    ts, traj = tr.rollout(ts)
    from stablemimic_jax.learning.losses import gae
    p = tr.cfg.ppo
    adv, tgt = gae(traj.rewards, traj.values, traj.bootstrap_value, traj.dones * (1 - traj.truncations),
                   traj.truncations, traj.truncation_values, p.gamma, p.lam)
    batch = PPOBatch(actor_obs=traj.obs, critic_obs=traj.critic_obs, actions=traj.actions, log_prob=traj.log_prob,
                     mean=traj.mean, log_std=traj.log_std, advantages=adv, value_targets=tgt, values=traj.values,
                     gate_target=traj.gate_target, regime=traj.regime, dones=traj.dones,
                     is_transition=traj.is_transition)
    loss_fn = jax.jit(lambda prm: ppo_loss(prm, tr.networks, ts.normalizer, batch, tr.loss_config))
    (_, m0) = loss_fn(ts.params)
    assert float(m0["approx_kl"]) == pytest.approx(0.0, abs=1e-6)
    grads = jax.grad(lambda prm: loss_fn(prm)[0])(ts.params)
    kls = []
    for lr in (1e-5, 1e-4, 1e-3):
        opt = optax.chain(clip_each_network(1.0), optax.adam(lr))
        upd, _ = opt.update(grads, opt.init(ts.params), ts.params)
        kls.append(float(loss_fn(optax.apply_updates(ts.params, upd))[1]["approx_kl"]))
    assert 0.0 < kls[0] < kls[1] < kls[2], kls


def test_metrics_log_every_term_and_cause(small_trainer):
    tr, ts0 = small_trainer
    ts, metrics = tr.update(*tr.rollout(jax.tree.map(jnp.copy, ts0)))
    for n in R.TERM_NAMES:
        assert f"reward/{n}" in metrics
        for regime in ("tracking", "recovery", "transition"):
            assert f"reward_{regime}/{n}" in metrics
    for c in TERMINATION_CAUSES:
        assert f"term/{c}" in metrics
    for k in ("episode/length_tracking", "episode/length_recovery", "ppo/grad_norm_actor", "ppo/grad_norm_critic",
              "guard/nonfinite_update"):
        assert k in metrics
    assert float(metrics["guard/nonfinite_update"]) == 0.0
    # the actor's statistics in two numbers: the newest frame's proprio and projected-gravity stds
    lay = tr.env.layout
    newest = np.asarray(ts.normalizer["actor"].std)[-lay.frame_size:]
    np.testing.assert_allclose(float(metrics["normalizer/actor_gravity_std"]),
                               newest[lay.frame_slice("projected_gravity")].mean(), rtol=1e-6)
    np.testing.assert_allclose(float(metrics["normalizer/actor_proprio_std"]),
                               newest[lay.group_slice("proprio")].mean(), rtol=1e-6)


def test_nonfinite_update_is_skipped(small_trainer):
    """An update that turns non-finite (here an entropy weight of 1e30, the update test_train's
    non-finite stop compiles too, so the compilation cache serves both) is skipped: params stay as
    they were and the skip is reported."""
    import copy
    from stablemimic_jax.learning.common import Compiled
    tr, ts0 = small_trainer
    bad = copy.copy(tr)
    bad.loss_config = dataclasses.replace(tr.loss_config, entropy_coef=1e30)
    bad.update = Compiled(bad._update_fn, (0,), "update")
    ts, traj = tr.rollout(jax.tree.map(jnp.copy, ts0))
    before = jax.tree.map(np.asarray, ts.params)
    ts, metrics = bad.update(ts, traj)
    assert float(metrics["guard/nonfinite_update"]) == 1.0
    jax.tree.map(np.testing.assert_array_equal, before, jax.tree.map(np.asarray, ts.params))
    assert int(ts.iteration) == 1


def _moved(a, b, mask, want):
    """The leaves of ``mask`` == ``want`` that differ between the trees a and b (path strings)."""
    flat = jax.tree_util.tree_flatten_with_path(a)[0]
    return [jax.tree_util.keystr(p) for (p, x), y, m in zip(flat, jax.tree.leaves(b), jax.tree.leaves(mask))
            if m == want and not np.array_equal(np.asarray(x), np.asarray(y))]


def test_freeze_motion_holds_the_motion_expert_and_its_input_scale(small_trainer):
    """``ppo.freeze=motion`` (a second stage): a PPO update leaves the motion expert bitwise as it
    was and the actor's observation statistics too, while the gate, the recovery expert, the std
    and the critic learn; the plain update moves the motion expert."""
    import copy
    from stablemimic_jax.learning.common import frozen_mask
    tr, ts0 = small_trainer
    ts, traj = tr.rollout(jax.tree.map(jnp.copy, ts0))
    mask = frozen_mask(ts.params, "motion")
    names = {jax.tree_util.keystr(p) for p, m in jax.tree_util.tree_flatten_with_path(mask)[0] if m}
    assert names and all("motion_expert" in n or "reference_skip" in n for n in names)
    fz = copy.copy(tr)
    fz.cfg = Cfg.apply_overrides(tr.cfg, ["ppo.freeze=motion"])
    held, m = jax.jit(fz._update_fn)(ts, traj)
    assert float(m["guard/nonfinite_update"]) == 0.0
    assert _moved(held.params, ts.params, mask, True) == []
    moved = _moved(held.params, ts.params, mask, False)
    for part in ("gate", "recovery_expert", "log_std", "critic"):
        assert any(part in n for n in moved), part
    jax.tree.map(np.testing.assert_array_equal, held.normalizer["actor"], ts.normalizer["actor"])
    assert int(held.normalizer["critic"].count) > int(ts.normalizer["critic"].count)
    before = jax.tree.map(np.asarray, ts.params)
    plain, _ = tr.update(ts, traj)  # (donates ts)
    assert _moved(plain.params, before, mask, True)
    with pytest.raises(ValueError, match="ppo.freeze=motion holds the MoE"):
        Cfg.validate_config(Cfg.apply_overrides(tr.cfg, ["actor=mlp", "ppo.freeze=motion"]))
    with pytest.raises(ValueError, match="ppo.freeze must be one of"):
        Cfg.validate_config(Cfg.apply_overrides(tr.cfg, ["ppo.freeze=gate"]))


def test_compile_ahead_compiles_the_loop_side_by_side_and_runs_as_compiled_on_call():
    """`common.compile_ahead`: the loop's programs are lowered from the shapes the program before
    returns and compiled in background threads; the first calls run those executables, with the
    results of programs compiled on their calls. A second call compiles nothing; a restored state
    skips ``init``; a sharded trainer, a test's stand-in and ``compile_ahead=false`` are left to
    compile on their calls."""
    from stablemimic_jax.learning.common import Compiled, compile_ahead
    traces = []

    def init(k):
        traces.append("init")
        return {"x": jnp.zeros(3) + k[0].astype(jnp.float32), "it": jnp.int32(0), "w": 1.0}

    def rollout(ts):
        traces.append("rollout")
        return dict(ts, it=ts["it"] + 1), ts["x"] * 2.0 + ts["w"]

    def update(ts, traj):
        traces.append("update")
        return dict(ts, x=ts["x"] + traj), {"loss": jnp.sum(traj)}

    class Toy:
        mesh = None

        def __init__(self):
            self._init = Compiled(init, (), "init")
            self.rollout = Compiled(rollout, (0,), "rollout")
            self.update = Compiled(update, (0,), "update")
            self._warm = Compiled(lambda ts, traj: ts, (0,), "normalizer_warmup")
            self.train_step = Compiled(lambda ts: update(*rollout(ts)), (0,), "train_step")

    def loop(tr):
        ts = tr._init(jax.random.PRNGKey(3))
        for _ in range(2):
            ts, traj = tr.rollout(ts)
            ts, m = tr.update(ts, traj)
        return jax.tree.map(np.asarray, (ts, m))

    plain = loop(Toy())
    tr = Toy()
    compile_ahead(tr)
    assert traces[-3:] == ["init", "rollout", "update"]
    assert [p._pending is not None for p in (tr._init, tr.rollout, tr.update, tr._warm, tr.train_step)] == \
        [True, True, True, False, False]
    n = len(traces)
    ahead = loop(tr)
    assert len(traces) == n  # no program was traced again on its call
    jax.tree.map(np.testing.assert_array_equal, ahead, plain)
    assert all(p.compile_s > 0 and p.waited_s >= 0 for p in (tr._init, tr.rollout, tr.update))
    compile_ahead(tr)
    assert len(traces) == n  # all compiled: nothing traced
    # a restored state: rollout and update only
    tr2 = Toy()
    compile_ahead(tr2, jax.eval_shape(init, jax.random.PRNGKey(0)))
    assert [p._pending is not None for p in (tr2._init, tr2.rollout, tr2.update)] == [False, True, True]
    jax.tree.map(np.testing.assert_array_equal, loop(tr2), plain)
    # sharded, or a stand-in for a program: nothing ahead
    tr3 = Toy()
    tr3.mesh = "a mesh"
    compile_ahead(tr3)
    tr4 = Toy()
    tr4.update = lambda ts, traj: update(ts, traj)
    compile_ahead(tr4)
    tr5 = Toy()
    tr5.cfg = TrainConfig(compile_ahead=False)
    compile_ahead(tr5)
    assert all(p._pending is None and p._exe is None for t in (tr3, tr4, tr5) for p in (t._init, t.rollout))


# ----------------------------------------------------------------------------- the termination table
def _term_ctx(dz_anchor=0.0, dz_ee=0.0, tilt=0.0):
    """A standing 3-body robot (anchor 0, end-effectors 1, 2) and a command moved by the given
    amounts: the anchor up by ``dz_anchor``, the end-effectors up by ``dz_ee``, the anchor tilted
    by ``tilt`` rad about x."""
    from stablemimic_jax.envs import terminations as T

    pos = jnp.array([[0.0, 0.0, 0.8], [0.2, 0.0, 0.1], [-0.2, 0.0, 0.1]])
    quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (3, 1))
    view = dict(pos=pos, quat=quat)
    cmd_pos = pos + jnp.array([[0.0, 0.0, dz_anchor], [0.0, 0.0, dz_ee], [0.0, 0.0, dz_ee]])
    cmd_quat = quat.at[0].set(jnp.array([jnp.cos(tilt / 2), jnp.sin(tilt / 2), 0.0, 0.0]))
    return T.TerminationContext(view=view, cmd=dict(pos=cmd_pos, quat=cmd_quat), anchor=0, ee_keys=(1, 2))


def test_each_termination_fires_past_its_threshold_only():
    from stablemimic_jax.config import RegimeConfig
    from stablemimic_jax.envs import terminations as T

    rg = RegimeConfig()
    assert T.TERMINATION_CAUSES[:len(T.TRACKING_TERMS)] == T.TRACKING_TERMS == tuple(
        t.name for t in T.termination_terms(rg))
    cases = {"tracking_anchor_height": dict(dz_anchor=0.3), "tracking_ee_height": dict(dz_ee=0.3),
             "tracking_anchor_ori": dict(tilt=1.6)}
    assert set(cases) == set(T.TRACKING_TERMS)
    assert not any(bool(v) for v in T.evaluate(_term_ctx(), rg).values())
    for name, kw in cases.items():
        ends = T.evaluate(_term_ctx(**kw), rg)
        assert {n for n, v in ends.items() if bool(v)} == {name}, (name, ends)
    # the threshold comes from the config: raised past the error, the term no longer fires
    high = dataclasses.replace(rg, anchor_height_error=0.35)
    assert not bool(T.evaluate(_term_ctx(dz_anchor=0.3), high)["tracking_anchor_height"])
