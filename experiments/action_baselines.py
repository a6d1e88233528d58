"""Returns of policies that learn nothing: ``python -m experiments.action_baselines --env ENV``.

A reference line for a learning curve: the mean episode return (per agent,
averaged over agents, as the training metrics report it) of

- continuous actions: zero actions and actions uniform in ``[-s, s]`` for
  each ``--scales`` entry ``s`` (default 0.3 and 1);
- discrete actions: actions uniform over each agent's available ones (its
  action count; an environment with availability masks draws among the
  available ones).

Each episode runs ``--episode-length`` steps and stops counting at the first
terminal step (an environment whose episodes end early), as the trainer's
episode returns do.  Prints a table: mean, standard deviation and standard
error over episodes, and the fraction of episodes still running at the end.
"""
from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from envs_jax.protocol import action_sizes, capabilities, is_continuous
from maac_jax.config import check_env_name
from maac_jax.environment import build_env


def uniform_actions(env, key, scale):
    """One joint action: continuous, uniform in ``[-scale, scale]`` (padding zero); discrete, uniform indices."""
    sizes = jnp.asarray(action_sizes(env))
    if is_continuous(env):
        width = int(max(env.action_dims))
        mask = jnp.arange(width)[None] < sizes[:, None]
        return scale * jax.random.uniform(key, (env.n_agents, width), minval=-1.0, maxval=1.0) * mask
    return jax.random.randint(key, (env.n_agents,), 0, sizes)


def episode_returns(env, params, key, n_episodes: int, length: int, scale: float):
    """``(returns [E], running [E])``: each episode's return up to its first terminal step, and whether it
    ran all ``length`` steps."""
    avail = capabilities(env).avail_actions

    def one(key):
        k_reset, k_steps = jax.random.split(key)
        _, state = env.reset(k_reset, params)

        def body(carry, k):
            state, ret, alive = carry
            k_act, k_env = jax.random.split(k)
            if avail:  # draw among the available actions
                logits = jnp.where(env.avail_actions(state), 0.0, -jnp.inf)
                actions = jax.random.categorical(k_act, logits, axis=-1)
            else:
                actions = uniform_actions(env, k_act, scale)
            _, state, reward, done, _ = env.step(k_env, state, actions, params)
            ret = ret + alive * jnp.mean(reward)
            alive = alive * (1.0 - jnp.any(done).astype(jnp.float32))
            return (state, ret, alive), None

        (_, ret, alive), _ = jax.lax.scan(body, (state, 0.0, 1.0), jax.random.split(k_steps, length))
        return ret, alive

    return jax.jit(jax.vmap(one))(jax.random.split(key, n_episodes))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True, help="an envs_jax task or jaxmarl:NAME")
    p.add_argument("--continuous", action="store_true", help="a particle task's continuous mode")
    p.add_argument("--env-kwargs", type=json.loads, default={}, metavar="JSON", help="the environment's keywords")
    p.add_argument("--episode-length", type=int, required=True)
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--scales", type=float, nargs="+", default=[0.3, 1.0],
                   help="continuous actions: the half-widths of the uniform policies (zero actions always)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        check_env_name(args.env)
    except ValueError as e:
        p.error(str(e))
    if args.episode_length < 1 or args.episodes < 1:
        p.error("--episode-length and --episodes must be at least 1")
    kwargs = dict(args.env_kwargs, **({"continuous": True} if args.continuous else {}))
    try:
        env = build_env(args.env, kwargs, args.episode_length)
    except (TypeError, ValueError) as e:
        p.error(f"cannot build {args.env} with {kwargs}: {e}")
    params = env.default_params.replace(max_steps=args.episode_length)
    policies = ([("zero actions", 0.0)] + [(f"uniform in +-{s:g}", s) for s in args.scales]
                if is_continuous(env) else [("uniform over the actions", 1.0)])
    print(f"{args.env}: {args.episodes} episodes of {args.episode_length} steps, seed {args.seed}")
    print("| policy | mean return | sd | s.e. | ran all steps |")
    print("|---|---|---|---|---|")
    for label, scale in policies:
        ret, alive = (np.asarray(x) for x in episode_returns(env, params, jax.random.PRNGKey(args.seed),
                                                             args.episodes, args.episode_length, scale))
        sd = ret.std(ddof=1) if len(ret) > 1 else float("nan")
        print(f"| {label} | {ret.mean():.3f} | {sd:.3f} | {sd / np.sqrt(len(ret)):.3f} | {alive.mean():.2f} |")


if __name__ == "__main__":
    main()
