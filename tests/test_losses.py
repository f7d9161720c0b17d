"""Losses: hand-computed GAE/surrogate/value cases, gate losses, adaptive lr, gate training, ppo_loss."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from brax.training.acme import running_statistics

from stablemimic_jax.learning import losses as L
from stablemimic_jax.config import PPOLossConfig
from stablemimic_jax.learning import networks as N

# --------------------------------------------------------------------------------------------- GAE


def test_gae_hand_computed_terminal_vs_truncation() -> None:
    gamma, lam = 0.9, 0.8
    rewards = jnp.ones((3, 2))
    values = jnp.array([[0.5, 0.5], [0.4, 0.4], [0.3, 0.3]])
    bootstrap = jnp.array([0.2, 0.2])
    terminal = jnp.array([[0, 0], [1, 0], [0, 0]])  # column 0 fails at t=1
    truncated = jnp.array([[0, 0], [0, 1], [0, 0]])  # column 1 times out at t=1
    # Column 0's truncation value is garbage: it must never be read (no truncation there).
    trunc_values = jnp.array([[100.0, 100.0], [100.0, 2.0], [100.0, 100.0]])
    adv, targets = L.gae(rewards, values, bootstrap, terminal, truncated, trunc_values, gamma, lam)
    # t=2: 1 + 0.9*0.2 - 0.3 = 0.88 in both columns.
    # column 0, t=1 terminal: 1 - 0.4 = 0.6;   t=0: (1 + 0.9*0.4 - 0.5) + 0.72*0.6 = 1.292
    # column 1, t=1 time-out: 1 + 0.9*2 - 0.4 = 2.4;   t=0: 0.86 + 0.72*2.4 = 2.588
    expected = np.array([[1.292, 2.588], [0.6, 2.4], [0.88, 0.88]])
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(targets, expected + np.asarray(values), rtol=1e-6)


def _gae_reference(r, v, boot, term, trunc, tv, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            nxt = boot[b] if t == T - 1 else v[t + 1, b]
            if term[t, b]:
                nxt, end = 0.0, True
            elif trunc[t, b]:
                nxt, end = tv[t, b], True
            else:
                end = False
            delta = r[t, b] + gamma * nxt - v[t, b]
            running = delta + gamma * lam * (0.0 if end else running)
            adv[t, b] = running
    return adv


def test_gae_matches_python_reference_loop() -> None:
    rng = np.random.default_rng(0)
    T, B = 12, 5
    r, v, tv = rng.normal(size=(T, B)), rng.normal(size=(T, B)), rng.normal(size=(T, B))
    boot = rng.normal(size=B)
    term = rng.random((T, B)) < 0.15
    trunc = rng.random((T, B)) < 0.15  # some steps carry both flags: termination wins
    adv, _ = jax.jit(L.gae, static_argnums=(6, 7))(
        *(jnp.asarray(x, jnp.float32) for x in (r, v, boot, term, trunc, tv)), 0.99, 0.95)
    np.testing.assert_allclose(adv, _gae_reference(r, v, boot, term, trunc, tv, 0.99, 0.95), rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------- PPO surrogate/value


@pytest.mark.parametrize("ratio, adv, expected", [
    (1.5, 1.0, -1.2),  # positive advantage, ratio above 1 + clip: clipped at 1.2
    (0.5, 1.0, -0.5),  # positive advantage, ratio below 1 - clip: not clipped (pessimistic side)
    (0.5, -1.0, 0.8),  # negative advantage, ratio below 1 - clip: clipped at 0.8
    (1.5, -1.0, 1.5),  # negative advantage, ratio above 1 + clip: not clipped
    (1.1, 2.0, -2.2),  # inside the trust region: plain ratio * advantage
])
def test_ppo_surrogate_hand_computed(ratio: float, adv: float, expected: float) -> None:
    old = jnp.array([-1.3])
    new = old + math.log(ratio)
    assert float(L.ppo_surrogate(new, old, jnp.array([adv]), clip=0.2)) == pytest.approx(expected, rel=1e-5)


def test_value_loss_hand_computed() -> None:
    values, old, target = jnp.array([1.5, 1.1]), jnp.array([1.0, 1.0]), jnp.array([2.0, 2.0])
    # sample 0: unclipped (1.5-2)^2 = 0.25, clipped value 1.2 -> 0.64 -> max 0.64; sample 1: 0.81.
    assert float(L.value_loss(values, target, old, clip=0.2)) == pytest.approx((0.64 + 0.81) / 2, rel=1e-6)
    assert float(L.value_loss(values, target, old, clip=0.2, clipped=False)) == pytest.approx(
        (0.25 + 0.81) / 2, rel=1e-6)


def test_adaptive_lr_rule() -> None:
    f = jax.jit(L.adaptive_lr)
    assert float(f(1e-3, 0.03)) == pytest.approx(1e-3 / 1.5)  # kl > 2 * desired
    assert float(f(1e-3, 0.004)) == pytest.approx(1.5e-3)  # kl < desired / 2
    assert float(f(1e-3, 0.01)) == pytest.approx(1e-3)  # in band
    assert float(f(1e-3, 0.0)) == pytest.approx(1e-3)  # rsl_rl only raises for kl > 0
    assert float(f(9e-3, 0.001)) == pytest.approx(1e-2)  # clipped at lr_max
    assert float(f(1.2e-5, 1.0)) == pytest.approx(1e-5)  # clipped at lr_min


# ------------------------------------------------------------------------------------ gate losses


def test_gate_cross_entropy_minimal_at_target() -> None:
    y = jnp.array([[0.7, 0.3], [0.1, 0.9]])
    at_target = float(L.gate_cross_entropy(jnp.log(y), y))
    entropy_y = float(jnp.mean(-jnp.sum(y * jnp.log(y), -1)))
    assert at_target == pytest.approx(entropy_y, rel=1e-6)
    assert float(L.gate_cross_entropy(jnp.log(y) + 5.0, y)) == pytest.approx(at_target, rel=1e-6)  # shift-invariant
    for delta in (jnp.array([0.3, 0.0]), jnp.array([-0.3, 0.0]), jnp.array([0.0, 1.0])):
        assert float(L.gate_cross_entropy(jnp.log(y) + delta, y)) > at_target + 1e-4
    grad = jax.grad(L.gate_cross_entropy)(jnp.log(y), y)
    np.testing.assert_allclose(grad, 0.0, atol=1e-6)
    # Hard target: -log w_target, finite even for very confident wrong logits (log_softmax).
    hard = float(L.gate_cross_entropy(jnp.array([[100.0, -100.0]]), jnp.array([[0.0, 1.0]])))
    assert hard == pytest.approx(200.0, rel=1e-5)


def test_gate_temporal_consistency() -> None:
    w = jnp.array([[1.0, 0.0], [0.8, 0.2], [0.8, 0.2]])[:, None, :]  # (T=3, B=1, 2)
    same = jnp.zeros((3, 1), jnp.int32)
    no_done = jnp.zeros((3, 1))
    # pairs: ||(−0.2, 0.2)||^2 = 0.08 and 0 -> mean 0.04
    assert float(L.gate_temporal_consistency(w, same, no_done)) == pytest.approx(0.04, rel=1e-5)
    constant = jnp.broadcast_to(jnp.array([0.3, 0.7]), (5, 4, 2))
    assert float(L.gate_temporal_consistency(constant, jnp.zeros((5, 4), jnp.int32), jnp.zeros((5, 4)))) == 0.0
    # The change 0 -> 1 crosses a regime change: excluded, only the constant pair remains.
    regime_change = jnp.array([[0], [1], [1]])
    assert float(L.gate_temporal_consistency(w, regime_change, no_done)) == 0.0
    # ...or an episode boundary (done at t=0).
    done_at_0 = jnp.array([[1.0], [0.0], [0.0]])
    assert float(L.gate_temporal_consistency(w, same, done_at_0)) == 0.0
    # A later regime change does not hide the in-regime change 0 -> 1.
    assert float(L.gate_temporal_consistency(w, jnp.array([[0], [0], [2]]), no_done)) == pytest.approx(0.08, rel=1e-5)
    # No valid pair at all -> 0 (not NaN).
    assert float(L.gate_temporal_consistency(w, jnp.array([[0], [1], [2]]), no_done)) == 0.0


def test_transition_expert_alignment() -> None:
    base = jnp.zeros((3, N.ACTION))
    experts = jnp.stack([base, base + jnp.array([[1.0], [2.0], [0.0]])], axis=-2)  # (3, 2, 29)
    mask = jnp.array([1.0, 0.0, 1.0])
    # transition samples 0 and 2: squared distances 29 and 0 -> mean 14.5 (sample 1 is ignored).
    assert float(L.transition_expert_alignment(experts, mask)) == pytest.approx(14.5, rel=1e-6)
    assert float(L.transition_expert_alignment(experts, jnp.zeros(3))) == 0.0
    agree = jnp.stack([base + 0.4, base + 0.4], axis=-2)
    assert float(L.transition_expert_alignment(agree, jnp.ones(3))) == 0.0


def test_gate_cross_entropy_training_separates_regimes() -> None:
    """Adam on the gate CE alone: tracking inputs -> motion expert, recovery inputs -> recovery."""
    nets = N.make_networks("moe")
    params = nets.init(jax.random.PRNGKey(0))
    n = 64
    rng = jax.random.split(jax.random.PRNGKey(1), 3)
    frames = jax.random.normal(rng[0], (2 * n, N.HISTORY, N.FRAME))  # random commands everywhere
    cluster = jnp.concatenate([jnp.full((n, 1, 1), 1.0), jnp.full((n, 1, 1), -1.0)])
    proprio = cluster + 0.3 * jax.random.normal(rng[1], (2 * n, N.HISTORY, N.PROPRIO_DIM))
    obs = frames.at[..., N.COMMAND_DIM + N.GETUP_DIM:].set(proprio).reshape(2 * n, N.ACTOR_OBS)
    target = jnp.concatenate([jnp.tile(jnp.array([[1.0, 0.0]]), (n, 1)),  # tracking
                              jnp.tile(jnp.array([[0.0, 1.0]]), (n, 1))])  # recovery

    def loss_fn(p):
        _, _, aux = nets.actor_apply(p, obs)
        return L.gate_cross_entropy(aux["gate_logits"], target)

    def motion_weight(p):
        return nets.actor_apply(p, obs)[2]["gate_weights"][:, N.GATE_MOTION]

    w0 = motion_weight(params)
    assert 0.1 < float(jnp.mean(w0[:n])) < 0.9 and 0.1 < float(jnp.mean(w0[n:])) < 0.9

    opt = optax.adam(1e-3)

    @jax.jit
    def step(p, s):
        grads = jax.grad(loss_fn)(p)
        updates, s = opt.update(grads, s, p)
        return optax.apply_updates(p, updates), s

    state = opt.init(params)
    for _ in range(60):
        params, state = step(params, state)
    w = motion_weight(params)
    assert float(jnp.min(w[:n])) > 0.9
    assert float(jnp.max(w[n:])) < 0.1


# -------------------------------------------------------------------------------------- ppo_loss

T, B = 4, 3


def _batch(nets: N.Networks, params: dict, norm: N.NormalizerParams, seed: int = 0) -> L.PPOBatch:
    keys = jax.random.split(jax.random.PRNGKey(seed), 6)
    actor_obs = 2.0 + 3.0 * jax.random.normal(keys[0], (T, B, N.ACTOR_OBS))
    critic_obs = -1.0 + 2.0 * jax.random.normal(keys[1], (T, B, N.CRITIC_OBS))
    mean, log_std, _ = nets.actor_apply(params, running_statistics.normalize(actor_obs, norm["actor"]))
    values = nets.critic_apply(params, running_statistics.normalize(critic_obs, norm["critic"]))
    actions = N.sample(keys[2], mean, log_std)
    regime = jnp.array([[0, 0, 1], [0, 2, 1], [2, 2, 1], [1, 1, 1]])
    gate_target = jnp.stack([(regime == 0) + 0.5 * (regime == 2), (regime == 1) + 0.5 * (regime == 2)],
                            axis=-1).astype(jnp.float32)
    return L.PPOBatch(
        actor_obs=actor_obs, critic_obs=critic_obs, actions=actions,
        log_prob=N.log_prob(mean, log_std, actions), mean=mean,
        log_std=jnp.broadcast_to(log_std, mean.shape),
        advantages=jax.random.normal(keys[3], (T, B)),
        value_targets=values + jax.random.normal(keys[4], (T, B)),
        values=values, gate_target=gate_target, regime=regime,
        dones=jnp.zeros((T, B)).at[1, 0].set(1.0), is_transition=(regime == 2).astype(jnp.float32))


# The loss view spelled out (PPOLossConfig has no defaults): rsl_rl's summed entropy, no obs clip.
CONFIG = PPOLossConfig(entropy_coef=0.005, alignment_coef=0.05, clip=0.2, value_coef=1.0, value_clipped=True,
                       gate_ce_coef=0.1, consistency_coef=0.01, transition_ce_weight=1.0,
                       entropy_reduction="sum", obs_clip=None)


def _combined(m: dict, c: PPOLossConfig) -> float:
    return float(m["surrogate"] + c.value_coef * m["value"] - c.entropy_coef * m["entropy"]
                 + c.gate_ce_coef * m["gate_ce"] + c.consistency_coef * m["gate_consistency"]
                 + c.alignment_coef * m["expert_alignment"])


def _fitted_normalizer(seed: int) -> N.NormalizerParams:
    keys = jax.random.split(jax.random.PRNGKey(seed), 2)
    return N.update_normalizer_params(
        N.init_normalizer_params(),
        2.0 + 3.0 * jax.random.normal(keys[0], (32, N.ACTOR_OBS)),
        -1.0 + 2.0 * jax.random.normal(keys[1], (32, N.CRITIC_OBS)))


def test_ppo_loss_at_rollout_params() -> None:
    nets = N.make_networks("moe")
    params = nets.init(jax.random.PRNGKey(0))
    norm = _fitted_normalizer(7)
    batch = _batch(nets, params, norm)
    loss_fn = jax.jit(lambda p, b: L.ppo_loss(p, nets, norm, b, CONFIG))
    loss, m = loss_fn(params, batch)
    assert float(m["approx_kl"]) == pytest.approx(0.0, abs=1e-5)
    assert float(m["clip_fraction"]) == 0.0
    assert float(m["surrogate"]) == pytest.approx(0.0, abs=1e-5)  # ratio 1, normalized advantages
    assert float(m["value"]) > 0.0 and float(m["gate_ce"]) > 0.0
    assert float(m["gate_consistency"]) > 0.0 and float(m["expert_alignment"]) > 0.0
    assert float(m["entropy"]) == pytest.approx(float(N.entropy(0.0)), rel=1e-6)
    assert float(loss) == pytest.approx(_combined(m, CONFIG), rel=1e-5)
    assert float(m["loss"]) == float(loss)

    grads = jax.grad(lambda p: loss_fn(p, batch)[0])(params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    for part in ("motion_expert", "recovery_expert", "gate"):
        assert float(optax.tree.norm(grads["actor"][part])) > 0.0
    assert float(optax.tree.norm(grads["critic"])) > 0.0

    # A changed policy: KL > 0 equals the mean per-sample KL, the surrogate moves off 0.
    moved = dict(params, actor=dict(params["actor"], log_std=params["actor"]["log_std"] + 0.5))
    _, m2 = loss_fn(moved, batch)
    expected_kl = jnp.mean(N.kl_diag_gaussian(batch.mean, batch.log_std, batch.mean, 0.5))
    assert float(m2["approx_kl"]) == pytest.approx(float(expected_kl), rel=1e-4)
    assert float(m2["clip_fraction"]) > 0.0


def test_ppo_loss_normalizes_observations() -> None:
    """Loss with fitted normalizers on raw obs == loss with identity normalizers on normalized obs."""
    nets = N.make_networks("moe")
    params = nets.init(jax.random.PRNGKey(0))
    norm = _fitted_normalizer(3)
    batch = _batch(nets, params, norm)
    pre = batch._replace(actor_obs=running_statistics.normalize(batch.actor_obs, norm["actor"]),
                         critic_obs=running_statistics.normalize(batch.critic_obs, norm["critic"]))
    _, m_raw = L.ppo_loss(params, nets, norm, batch, CONFIG)
    _, m_pre = L.ppo_loss(params, nets, N.init_normalizer_params(), pre, CONFIG)
    _, m_wrong = L.ppo_loss(params, nets, N.init_normalizer_params(), batch, CONFIG)
    for key in ("loss", "value", "gate_ce", "approx_kl"):
        assert float(m_raw[key]) == pytest.approx(float(m_pre[key]), rel=1e-4, abs=1e-6)
    assert abs(float(m_wrong["value"]) - float(m_raw["value"])) > 1e-3


def test_ppo_loss_mlp_actor_has_no_gate_terms() -> None:
    nets = N.make_networks("mlp")
    params = nets.init(jax.random.PRNGKey(0))
    norm = N.init_normalizer_params()
    batch = _batch(nets, params, norm)
    loss, m = jax.jit(lambda p, b: L.ppo_loss(p, nets, norm, b, CONFIG))(params, batch)
    assert float(m["gate_ce"]) == float(m["gate_consistency"]) == float(m["expert_alignment"]) == 0.0
    assert float(loss) == pytest.approx(_combined(m, CONFIG), rel=1e-5)
    assert float(m["approx_kl"]) == pytest.approx(0.0, abs=1e-5)
