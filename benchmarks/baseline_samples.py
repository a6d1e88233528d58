"""The K of MAAC's continuous baseline: ``python -m benchmarks.baseline_samples [--env coop_nav] [--ks 1 2 4 8 16 32]``.

MAAC with continuous actions estimates each agent's baseline ``b_i =
E_{a_i' ~ pi_i} Q_i(o, (a_i', a_-i))`` from ``K`` fresh own actions
(:func:`maac_jax.methods.sac.make_continuous_losses`).  The estimate is
unbiased for every ``K`` (``tests/test_maac_continuous.py`` checks it against
a closed form), so ``K`` trades the variance of the policy gradient against
the cost of an update iteration.  For each ``K``, at the method's default
sizes and batch 1024 on the task's continuous mode, after ``--warmup``
episode batches of training (so the critic is not a fresh initialisation),
on one fixed minibatch and state, this prints:

- ``baseline sd``: the standard deviation of the ``K``-sample baseline over
  draws, averaged over transitions and agents (a draw is all agents' actions
  and the ``K`` own samples: only the own samples' part falls with ``K``; the
  other agents' drawn actions, which ``b_i`` conditions on, set a floor);
- ``advantage sd``: the same for the advantage ``Q_i(o, a) - b_i`` the policy
  gradient weighs ``grad log pi`` with (the draw of ``a`` included);
- ``grad rel. var``: ``E|g - E g|^2 / |E g|^2`` of the whole policy gradient
  over ``--draws`` draws (lower is better; the ``K``-independent part comes
  from the draw of the actions themselves);
- ``s / iteration``: seconds of one jitted update iteration (critic, policies,
  targets), the median of 5, and its ratio to ``K = 1``, timed in the same
  process.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from maac_jax import default_config, make_train
from maac_jax.continuous import TanhGaussian
from maac_jax.methods import Data
from maac_jax.methods.sac import loss_config, make_continuous_losses


def measure(env: str, ks, warmup: int, draws: int, seed: int = 0) -> list[dict]:
    base = default_config(env, method="maac", env_kwargs={"continuous": True}, seed=seed)
    trainer = make_train(base)
    state = trainer.init(jax.random.PRNGKey(seed))
    state, _ = jax.jit(trainer.run, static_argnums=2)(state, 0, warmup)
    step = warmup * base.episode_length - 1
    data = Data(trainer.buffer, state.buffer, step, 0, base.normalize_rewards)
    batch = data.sample(jax.random.PRNGKey(seed + 1), base.batch_size)
    learner, env_ = trainer.learner, trainer.env
    policy, critic = learner.networks["policy"], learner.networks["critic"]
    dist = TanhGaussian(env_.action_dims)
    ls = state.learner
    raw = policy.apply({"params": ls.policy_params, "batch_stats": ls.policy_stats}, batch.obs, train=True,
                       mutable=["batch_stats"])[0]
    rows = []
    for k in ks:
        _, policy_loss = make_continuous_losses(policy, dist, critic, loss_config(base.method), k)

        # (arrays as arguments, not closed over: XLA would constant-fold them)
        @jax.jit
        def spread(key, raw, critic_params, obs, k=k):
            k_act, k_base = jax.random.split(key)
            drawn = dist.sample(raw, k_act)
            own = dist.sample(jnp.broadcast_to(raw, (k,) + raw.shape), k_base).action
            q, sample_q, _ = critic.apply({"params": critic_params}, obs, drawn.action, own_samples=own)
            return jnp.mean(sample_q, axis=0), q - jnp.mean(sample_q, axis=0)

        @jax.jit
        def grad(key, learner_state, obs, policy_loss=policy_loss):
            g = jax.grad(lambda p: policy_loss(p, learner_state.policy_stats, learner_state.critic_params, obs,
                                               key)[0])(learner_state.policy_params)
            return jnp.concatenate([x.ravel() for x in jax.tree.leaves(g)])

        keys = jax.random.split(jax.random.PRNGKey(seed + 2 + k), draws)
        b, adv = zip(*(spread(kk, raw, ls.critic_params, batch.obs) for kk in keys))
        grads = np.stack([np.asarray(grad(kk, ls, batch.obs)) for kk in keys])
        mean_g = grads.mean(axis=0)
        rel_var = float(np.mean(np.sum((grads - mean_g) ** 2, axis=1)) / np.sum(mean_g ** 2))
        config = base.replace(method=base.method.replace(baseline_samples=k))
        tr = make_train(config)
        it = jax.jit(lambda s, key, tr=tr: tr.update_iteration(s, step, key)[0])
        jax.block_until_ready(it(state, jax.random.PRNGKey(0)))
        times = []
        for r in range(5):
            t = time.perf_counter()
            jax.block_until_ready(it(state, jax.random.PRNGKey(r)))
            times.append(time.perf_counter() - t)
        rows.append(dict(k=k, baseline_sd=float(np.mean(np.std(np.stack(b), axis=0))),
                         advantage_sd=float(np.mean(np.std(np.stack(adv), axis=0))), grad_rel_var=rel_var,
                         seconds=float(np.median(times))))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="coop_nav", choices=["coop_nav", "ctc", "rover_tower"])
    p.add_argument("--ks", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    p.add_argument("--warmup", type=int, default=20, help="episode batches trained before measuring")
    p.add_argument("--draws", type=int, default=32, help="draws per K for the spreads")
    args = p.parse_args(argv)
    rows = measure(args.env, args.ks, args.warmup, args.draws)
    print(f"MAAC continuous {args.env}, default sizes, batch 1024, after {args.warmup} episode batches; "
          f"{args.draws} draws per K; device {jax.devices()[0].platform}")
    print(f"{'K':>3} {'baseline sd':>12} {'advantage sd':>13} {'grad rel. var':>14} {'s / iteration':>14} "
          f"{'x K=1':>6}")
    first = rows[0]["seconds"]
    for r in rows:
        print(f"{r['k']:>3} {r['baseline_sd']:>12.4f} {r['advantage_sd']:>13.4f} {r['grad_rel_var']:>14.3f} "
              f"{r['seconds']:>14.4f} {r['seconds'] / first:>6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
