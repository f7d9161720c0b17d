"""How far one gradient burst moves an actor parameter under Adam, whatever the clip.

    python docs/gpu_h100_stage2_ab/adam_steps.py

Adam divides each parameter's running mean gradient by the root of its running mean square, so
its step does not depend on the gradient's scale: a global norm clip (``wm.policy_max_grad_norm``)
or the per-trajectory clip (``wm.bptt_clip_ratio``) rescales a burst and changes nothing here. What
a burst does is hit parameters whose gradient was small before it. Such a parameter then moves
(1 - b1) / sqrt(1 - b2) x lr at once, and keeps moving while the first moment decays faster than
the root of the second: in all, (1 - b1) / sqrt(1 - b2) / (1 - b1 / sqrt(b2)) x lr.

This runs ``optax.adam`` itself (the optimizer of ``learning/wm.py`` ``make_optimizer``, behind
the same ``clip_by_global_norm``) on 4,096 parameters: 500 steps of zero-mean noise (std 1e-4 per
parameter: quiet, no direction), one step of a coherent burst (1e3 on every parameter, then
clipped to a global norm of 1.0), then 100 quiet steps. It prints the mean |displacement| per
parameter over the 101 steps from the burst on, against the same steps without it, in units of
the learning rate and in weight units, for the run's settings and the alternatives one ``--set``
away.
"""

import jax
import jax.numpy as jnp
import optax

N = 4096


def displacement(lr: float, b2: float, burst: bool, clip: float = 1.0) -> float:
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr, b2=b2))
    p = jnp.zeros(N)
    state = opt.init(p)
    keys = iter(jax.random.split(jax.random.PRNGKey(0), 601))
    quiet = lambda: 1e-4 * jax.random.normal(next(keys), (N,))  # noqa: E731
    for _ in range(500):
        upd, state = opt.update(quiet(), state, p)
        p = optax.apply_updates(p, upd)
    start = p
    for k in range(101):
        g = jnp.full(N, 1e3) if (burst and k == 0) else quiet()
        upd, state = opt.update(g, state, p)
        p = optax.apply_updates(p, upd)
    return float(jnp.mean(jnp.abs(p - start)))


def main() -> None:
    print("| setting | lr | b2 | after one burst (lr units) | without it (lr units) | analytic (no gradient before the burst) | after one burst (weight units) |")
    print("|---|---|---|---|---|---|---|")
    for name, lr, b2 in (("the stretches' (wm.policy_lr=1.2e-3)", 1.2e-3, 0.999),
                         ("wm.policy_b2=0.95 (XMimic's)", 1.2e-3, 0.95),
                         ("wm.policy_lr=3e-4 (the default)", 3e-4, 0.999)):
        b1 = 0.9
        analytic = (1 - b1) / (1 - b2) ** 0.5 / (1 - b1 / b2 ** 0.5)
        hit, calm = displacement(lr, b2, True), displacement(lr, b2, False)
        print(f"| {name} | {lr:g} | {b2} | {hit / lr:.1f} | {calm / lr:.1f} | {analytic:.1f} | {hit:.4f} |")


if __name__ == "__main__":
    main()
