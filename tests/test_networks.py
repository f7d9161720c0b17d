"""Networks: exact parameter counts vs. the paper, gate behaviour, Gaussian helpers, normalization."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics

from stablemimic_jax.learning import networks as N


@pytest.fixture(scope="module")
def moe() -> tuple[N.Networks, dict]:
    nets = N.make_networks("moe")
    return nets, nets.init(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def mlp() -> tuple[N.Networks, dict]:
    nets = N.make_networks("mlp")
    return nets, nets.init(jax.random.PRNGKey(1))


def _dense(n_in: int, n_out: int) -> int:
    return n_in * n_out + n_out


def test_layout_constants() -> None:
    assert (N.FRAME, N.ACTOR_OBS, N.GATE_OBS, N.CRITIC_OBS, N.ACTION) == (221, 884, 372, 1428, 29)


def test_obs_layout_sizes_against_the_paper() -> None:
    from stablemimic_jax.envs import env as E
    from stablemimic_jax.deploy import export
    from stablemimic_jax.envs import obs

    lay = obs.make_layout()
    assert (lay.actor_size, lay.gate_size, lay.critic_size) == (884, 372, 1428)
    assert (lay.group_size("command"), lay.group_size("getup"), lay.group_size("proprio")) == (64, 64, 93)
    assert lay == obs.LAYOUT == N.make_networks().layout
    assert dict(lay.critic_layout) == {"history_with_getup": 884, "key_bodies": 504, "floor_contact": 17,
                                       "randomization": 6, "regime_and_timers": 17}
    assert (E.FRAME_DIM, E.CRITIC_DIM, E.COMMAND_DIM, E.GETUP_DIM, E.PROPRIO_DIM) == (221, 1428, 64, 64, 93)
    # the 58 un-noised command entries, 6 anchor-orientation noise entries, get-up and last action clean
    from stablemimic_jax.config import NoiseConfig

    nz = np.flatnonzero(lay.noise_scale(NoiseConfig()))
    assert nz[0] == 58 and len(nz) == 6 + 3 + 3 + 29 + 29
    np.testing.assert_array_equal(export.gate_indices(), np.concatenate(
        [f * 221 + 128 + np.arange(93) for f in range(4)]))
    assert "actor obs 884 = 4 history frames" in obs.LAYOUT.describe()


@pytest.mark.parametrize("history", [2, 6])
def test_other_history_lengths_build_consistent_networks(history) -> None:
    from stablemimic_jax.envs import obs

    lay = obs.make_layout(history=history)
    assert lay.actor_size == history * 221 and lay.gate_size == history * 93
    assert lay.critic_size == history * 221 + 504 + 17 + 6 + 17
    nets = N.make_networks("moe", layout=lay)
    params = nets.init(jax.random.PRNGKey(0))
    assert params["actor"]["gate"]["hidden_0"]["kernel"].shape == (lay.gate_size, 128)
    mean, _, aux = nets.actor_apply(params, jnp.ones((3, lay.actor_size)))
    assert mean.shape == (3, 29) and aux["gate_weights"].shape == (3, 2)
    assert nets.critic_apply(params, jnp.ones((3, lay.critic_size))).shape == (3,)
    norm = N.init_normalizer_params(layout=lay)
    assert norm["actor"].mean.shape == (lay.actor_size,) and norm["critic"].mean.shape == (lay.critic_size,)


def test_moe_param_count_matches_paper_exactly(moe) -> None:
    _, params = moe
    expert = _dense(884, 512) + _dense(512, 256) + _dense(256, 128) + _dense(128, 29)
    gate = _dense(372, 128) + _dense(128, 64) + _dense(64, 2)
    assert expert == 621_085 and gate == 56_130
    actor = params["actor"]
    assert N.param_count(actor["motion_expert"]) == expert
    assert N.param_count(actor["recovery_expert"]) == expert
    assert N.param_count(actor["gate"]) == gate
    assert actor["log_std"].shape == ()  # one shared scalar std
    # 2 * 621,085 + 56,130 + 1 (scalar std) = 1,298,301: the paper's number, so the paper's std is
    # scalar too (a 29-D std would give 1,298,329).
    assert N.param_count(actor) == 2 * expert + gate + 1 == N.PAPER_MOE_ACTOR_PARAMS == 1_298_301


def test_mlp_param_count_differs_from_paper_by_the_std_size(mlp) -> None:
    _, params = mlp
    trunk = _dense(884, 1024) + _dense(1024, 512) + _dense(512, 256) + _dense(256, 29)
    assert trunk == 1_569_821
    assert N.param_count(params["actor"]["policy"]) == trunk
    # Our ablation keeps the MoE actor's scalar std: 1,569,822. The paper's 1,569,850 is exactly
    # trunk + 29, i.e. a per-action (29-D) std; the difference is 29 - 1 = 28.
    assert N.param_count(params["actor"]) == trunk + 1 == 1_569_822
    assert N.PAPER_MLP_ACTOR_PARAMS - N.param_count(params["actor"]) == N.ACTION - 1 == 28
    assert trunk + N.ACTION == N.PAPER_MLP_ACTOR_PARAMS


def test_critic_param_count_matches_paper_exactly(moe, mlp) -> None:
    expected = _dense(1428, 512) + _dense(512, 256) + _dense(256, 128) + _dense(128, 1)
    for _, params in (moe, mlp):
        assert N.param_count(params["critic"]) == expected == N.PAPER_CRITIC_PARAMS == 896_001


def test_summary_lists_every_part(moe) -> None:
    _, params = moe
    text = N.summary(params)
    for label, count in [("actor/motion_expert", 621_085), ("actor/recovery_expert", 621_085),
                         ("actor/gate", 56_130), ("actor/log_std", 1), ("actor (total)", 1_298_301),
                         ("critic", 896_001), ("total", 1_298_301 + 896_001)]:
        line = next(row for row in text.splitlines() if row.startswith(label + " "))
        assert line.split()[-1] == f"{count:,}"


def test_make_networks_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError):
        N.make_networks("transformer")


def _structured_obs(batch: int = 3) -> jnp.ndarray:
    """obs[b, f*221 + j] = 10000*b + 1000*f + j: every entry names its frame and slot."""
    b = np.arange(batch)[:, None, None]
    f = np.arange(N.HISTORY)[None, :, None]
    j = np.arange(N.FRAME)[None, None, :]
    return jnp.asarray((10000 * b + 1000 * f + j).reshape(batch, N.ACTOR_OBS), jnp.float32)


def test_gate_obs_slices_proprio_of_each_frame() -> None:
    gate_obs = np.asarray(N.gate_obs_from_actor_obs(_structured_obs()))
    assert gate_obs.shape == (3, N.GATE_OBS)
    b = np.arange(3)[:, None, None]
    f = np.arange(N.HISTORY)[None, :, None]
    k = np.arange(N.PROPRIO_DIM)[None, None, :]
    expected = (10000 * b + 1000 * f + N.COMMAND_DIM + N.GETUP_DIM + k).reshape(3, N.GATE_OBS)
    np.testing.assert_array_equal(gate_obs, expected)
    with pytest.raises(ValueError):
        N.gate_obs_from_actor_obs(jnp.zeros((2, 883)))


def test_moe_outputs_blend_and_gate_sums_to_one(moe) -> None:
    nets, params = moe
    obs = jax.random.normal(jax.random.PRNGKey(2), (5, 7, N.ACTOR_OBS))
    mean, log_std, aux = nets.actor_apply(params, obs)
    assert mean.shape == (5, 7, N.ACTION) and log_std.shape == ()
    assert aux["gate_weights"].shape == (5, 7, 2) and aux["expert_means"].shape == (5, 7, 2, N.ACTION)
    w = aux["gate_weights"]
    np.testing.assert_allclose(jnp.sum(w, -1), 1.0, atol=1e-6)
    np.testing.assert_allclose(w, jax.nn.softmax(aux["gate_logits"], -1), atol=1e-6)
    blended = w[..., 0:1] * aux["expert_means"][..., 0, :] + w[..., 1:2] * aux["expert_means"][..., 1, :]
    np.testing.assert_allclose(mean, blended, atol=1e-5)
    # The two experts are independently initialized, so they disagree.
    assert float(jnp.max(jnp.abs(aux["expert_means"][..., 0, :] - aux["expert_means"][..., 1, :]))) > 1e-2
    assert float(log_std) == pytest.approx(0.0)


def test_init_std_sets_log_std() -> None:
    nets = N.make_networks("moe", init_std=0.5)
    params = nets.init(jax.random.PRNGKey(0))
    assert float(params["actor"]["log_std"]) == pytest.approx(math.log(0.5))
    mlp_params = N.make_networks("mlp", init_std=0.3).init(jax.random.PRNGKey(0))
    assert float(mlp_params["actor"]["log_std"]) == pytest.approx(math.log(0.3))


def test_gate_temperature_scales_logits(moe) -> None:
    _, params = moe
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(3), (64, N.ACTOR_OBS))
    _, _, aux1 = N.make_networks("moe", gate_tau=1.0).actor_apply(params, obs)
    _, _, aux_hot = N.make_networks("moe", gate_tau=0.25).actor_apply(params, obs)
    _, _, aux_cold = N.make_networks("moe", gate_tau=4.0).actor_apply(params, obs)
    np.testing.assert_allclose(aux_hot["gate_logits"], aux1["gate_logits"] / 0.25, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(aux_hot["gate_weights"], jax.nn.softmax(aux1["gate_logits"] * 4.0), atol=1e-5)
    dist = [float(jnp.mean(jnp.abs(a["gate_weights"][:, 0] - 0.5))) for a in (aux_cold, aux1, aux_hot)]
    assert dist[0] < dist[1] < dist[2]  # a lower temperature gives a sharper (more decisive) gate


def test_gate_ignores_command_and_getup_slots(moe) -> None:
    nets, params = moe
    obs = jax.random.normal(jax.random.PRNGKey(4), (6, N.ACTOR_OBS))
    frames = obs.reshape(6, N.HISTORY, N.FRAME)
    changed = frames.at[..., : N.COMMAND_DIM + N.GETUP_DIM].add(
        jax.random.normal(jax.random.PRNGKey(5), (6, N.HISTORY, N.COMMAND_DIM + N.GETUP_DIM)))
    mean_a, _, aux_a = nets.actor_apply(params, obs)
    mean_b, _, aux_b = nets.actor_apply(params, changed.reshape(6, N.ACTOR_OBS))
    np.testing.assert_array_equal(aux_a["gate_logits"], aux_b["gate_logits"])
    assert float(jnp.max(jnp.abs(mean_a - mean_b))) > 1e-3  # the experts do see the command
    # ...while changing the proprio part does move the gate.
    proprio_changed = frames.at[..., N.COMMAND_DIM + N.GETUP_DIM:].add(1.0).reshape(6, N.ACTOR_OBS)
    _, _, aux_c = nets.actor_apply(params, proprio_changed)
    assert float(jnp.max(jnp.abs(aux_a["gate_logits"] - aux_c["gate_logits"]))) > 1e-4


def test_mlp_actor_and_critic_shapes(mlp) -> None:
    nets, params = mlp
    mean, log_std, aux = nets.actor_apply(params, jnp.ones((4, 2, N.ACTOR_OBS)))
    assert mean.shape == (4, 2, N.ACTION) and log_std.shape == () and aux == {}
    assert nets.critic_apply(params, jnp.ones((4, 2, N.CRITIC_OBS))).shape == (4, 2)


def test_networks_is_hashable_for_jit_static_args(moe) -> None:
    nets, params = moe
    hash(nets)
    f = jax.jit(lambda p, o, n: n.actor_apply(p, o)[0], static_argnums=2)
    assert f(params, jnp.zeros((1, N.ACTOR_OBS)), nets).shape == (1, N.ACTION)


def test_log_prob_and_entropy_match_closed_forms() -> None:
    rng = np.random.default_rng(0)
    mean = jnp.asarray(rng.normal(size=(3, N.ACTION)), jnp.float32)
    action = jnp.asarray(rng.normal(size=(3, N.ACTION)), jnp.float32)
    log_std = jnp.float32(-0.3)
    expected = jax.scipy.stats.norm.logpdf(action, mean, jnp.exp(log_std)).sum(-1)
    np.testing.assert_allclose(N.log_prob(mean, log_std, action), expected, rtol=1e-5)
    closed = N.ACTION * (0.5 * math.log(2 * math.pi * math.e) - 0.3)
    assert float(N.entropy(log_std, N.ACTION)) == pytest.approx(closed, rel=1e-5)
    # Per-dim log-std (…, A) also works and reduces to the same value when all dims are equal.
    assert float(N.entropy(jnp.full((N.ACTION,), -0.3), N.ACTION)) == pytest.approx(closed, rel=1e-5)


def test_sample_statistics() -> None:
    mean = jnp.full((20000, N.ACTION), 0.7)
    samples = N.sample(jax.random.PRNGKey(0), mean, jnp.float32(math.log(0.4)))
    assert samples.shape == mean.shape
    assert float(jnp.mean(samples)) == pytest.approx(0.7, abs=5e-3)
    assert float(jnp.std(samples)) == pytest.approx(0.4, rel=1e-2)


def test_kl_diag_gaussian() -> None:
    mean_old = jnp.zeros((2, N.ACTION))
    assert np.allclose(N.kl_diag_gaussian(mean_old, 0.1, mean_old, 0.1), 0.0, atol=1e-6)
    # Closed form per dim: log(s1/s0) + (s0^2 + d^2)/(2 s1^2) - 1/2, summed over 29 dims.
    s0, s1, d = 0.5, 0.8, 0.3
    per_dim = math.log(s1 / s0) + (s0**2 + d**2) / (2 * s1**2) - 0.5
    kl = N.kl_diag_gaussian(mean_old, jnp.float32(math.log(s0)), mean_old + d, jnp.float32(math.log(s1)))
    np.testing.assert_allclose(kl, N.ACTION * per_dim, rtol=1e-5)
    # Stored per-sample old log-std (T, B, A) broadcasts against a scalar new one.
    kl_b = N.kl_diag_gaussian(mean_old, jnp.full((2, N.ACTION), math.log(s0)), mean_old + d,
                              jnp.float32(math.log(s1)))
    np.testing.assert_allclose(kl_b, kl, rtol=1e-6)


def test_normalizer_wrappers_use_brax_running_statistics() -> None:
    norm = N.init_normalizer_params()
    actor_obs = 3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(0), (8, 16, N.ACTOR_OBS))
    critic_obs = -1.0 + 0.5 * jax.random.normal(jax.random.PRNGKey(1), (8, 16, N.CRITIC_OBS))
    # Identity before any update.
    np.testing.assert_allclose(running_statistics.normalize(actor_obs, norm["actor"]), actor_obs)
    norm = jax.jit(N.update_normalizer_params)(norm, actor_obs, critic_obs)
    a = running_statistics.normalize(actor_obs, norm["actor"]).reshape(-1, N.ACTOR_OBS)
    c = running_statistics.normalize(critic_obs, norm["critic"]).reshape(-1, N.CRITIC_OBS)
    np.testing.assert_allclose(jnp.mean(a, 0), 0.0, atol=1e-4)
    np.testing.assert_allclose(jnp.std(a, 0), 1.0, atol=1e-3)
    np.testing.assert_allclose(jnp.mean(c, 0), 0.0, atol=1e-4)
    np.testing.assert_allclose(jnp.std(c, 0), 1.0, atol=1e-3)


def test_normalizer_from_command_steps_only() -> None:
    """``ppo.normalizer_from="command"``: the actor's statistics are those of the command-regime
    steps alone (recovery steps weigh 0, however far off they lie); the critic's take all."""
    from stablemimic_jax.config import TrainConfig
    from stablemimic_jax.envs.regimes import RECOVERY, TRACKING, TRANSITION
    from stablemimic_jax.learning.common import normalizer_weights

    regime = jnp.asarray(np.random.default_rng(0).choice([TRACKING, TRANSITION, RECOVERY], size=(8, 16)))
    rec = (regime == RECOVERY)[..., None]
    actor_obs = jnp.where(rec, 50.0, 0.0) + jax.random.normal(jax.random.PRNGKey(0), (8, 16, N.ACTOR_OBS))
    critic_obs = jnp.where(rec, 50.0, 0.0) + jax.random.normal(jax.random.PRNGKey(1), (8, 16, N.CRITIC_OBS))
    cfg = TrainConfig()
    assert normalizer_weights(cfg, regime) is None
    cmd_cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, normalizer_from="command"))
    w = normalizer_weights(cmd_cfg, regime)
    norm = jax.jit(N.update_normalizer_params)(N.init_normalizer_params(), actor_obs, critic_obs, (), w)
    keep = np.asarray(~rec[..., 0]).reshape(-1)
    ref = N.update_normalizer_params(N.init_normalizer_params(), actor_obs.reshape(-1, N.ACTOR_OBS)[keep],
                                     critic_obs.reshape(-1, N.CRITIC_OBS))
    np.testing.assert_allclose(norm["actor"].mean, ref["actor"].mean, atol=1e-5)
    np.testing.assert_allclose(norm["actor"].std, ref["actor"].std, rtol=1e-4)
    np.testing.assert_allclose(norm["critic"].std, ref["critic"].std, rtol=1e-5)
    assert float(jnp.max(jnp.abs(norm["actor"].mean))) < 1.0 < float(jnp.min(norm["critic"].std))
    # a batch of recovery steps alone (e.g. the warm-up of a small run) leaves the actor's
    # statistics as they were, fresh ones included, instead of 0/0
    for start in (N.init_normalizer_params(), norm):
        none = N.update_normalizer_params(start, actor_obs, critic_obs, (), jnp.zeros((8, 16)))
        for new, prev in zip(jax.tree.leaves(none["actor"]), jax.tree.leaves(start["actor"])):
            np.testing.assert_array_equal(new, prev)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(none))


@pytest.mark.parametrize("kind,lead", [("moe", 0.0), ("mlp", 0.0), ("moe", 0.02)])
def test_reference_skip_makes_a_fresh_actor_replay_the_reference(kind, lead):
    """``reference_skip``: the motion expert's (the MLP's) mean is the same network's plus
    ``(q_ref - q_default) / action_scale`` of the newest frame's command joint positions, so the
    joint target ``q_default + action_scale * mu`` is ``q_ref`` plus the network's own term; the
    recovery expert is untouched; the normalizer leaves those entries raw (mean 0, std 1). With a
    lead (``ppo.reference_skip_lead``) the target is ``q_ref + lead * qd_ref`` of the newest frame's
    command joint velocities, left raw too."""
    from stablemimic_jax.robots import g1

    with_skip = N.make_networks(kind, reference_skip=True, robot=g1.SPEC, reference_skip_lead=lead)
    plain = N.make_networks(kind)
    params = with_skip.init(jax.random.PRNGKey(0))
    assert set(params["actor"]) - set(plain.init(jax.random.PRNGKey(0))["actor"]) == {"reference_skip"}
    assert N.has_reference_skip_lead(params["actor"]) == (lead > 0)
    idx = np.asarray(N.reference_skip_indices())
    assert idx.tolist() == list(range(3 * N.FRAME, 3 * N.FRAME + N.ACTION))  # newest frame, ref joint pos
    vidx = np.asarray(N.reference_skip_velocity_indices())
    assert vidx.tolist() == list(range(3 * N.FRAME + N.ACTION, 3 * N.FRAME + 2 * N.ACTION))  # its ref joint vel
    raw = np.concatenate([idx, vidx]) if lead else idx
    assert with_skip.raw_obs_indices == tuple(raw) and plain.raw_obs_indices == ()
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(5, N.ACTOR_OBS)).astype(np.float32)
    q_ref = g1.DEFAULT_JOINT_POS + rng.uniform(-0.5, 0.5, (5, N.ACTION)).astype(np.float32)
    qd_ref = rng.uniform(-1.0, 1.0, (5, N.ACTION)).astype(np.float32)
    obs[:, idx], obs[:, vidx] = q_ref, qd_ref
    m_skip, _, aux_skip = with_skip.actor_apply(params, jnp.asarray(obs))
    no_skip = {"actor": {k: v for k, v in params["actor"].items() if k != "reference_skip"}}
    m_plain, _, aux_plain = plain.actor_apply(no_skip, jnp.asarray(obs))
    expected = (q_ref + lead * qd_ref - g1.DEFAULT_JOINT_POS) / g1.ACTION_SCALE
    if kind == "moe":
        e_skip, e_plain = np.asarray(aux_skip["expert_means"]), np.asarray(aux_plain["expert_means"])
        np.testing.assert_allclose(e_skip[:, 0] - e_plain[:, 0], expected, rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(e_skip[:, 1], e_plain[:, 1])
    else:
        np.testing.assert_allclose(np.asarray(m_skip) - np.asarray(m_plain), expected, rtol=1e-5, atol=1e-4)
    norm = with_skip.update_normalizer(N.init_normalizer_params(), jnp.asarray(obs) * 3 + 1,
                                       jnp.zeros((5, N.CRITIC_OBS)))  # the trainers' call
    mean, std = np.asarray(norm["actor"].mean), np.asarray(norm["actor"].std)
    assert np.all(mean[raw] == 0.0) and np.all(std[raw] == 1.0)
    rest = np.setdiff1d(np.arange(N.ACTOR_OBS), raw)
    assert np.all(np.abs(mean[rest] - 1.0) < 5.0) and np.all(mean[rest] != 0.0)
