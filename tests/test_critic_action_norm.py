"""Critics that see the size of an action (continuous actions, ``critic_action_norm``).

With the reference codes' input batch norm over observations *and* actions, a batch-wide shift or rescaling of
one agent's actions is normalised away before any critic reads it: in the policy update ``Q_0`` moved by under
1e-3 of its spread when agent 0's sampled actions were all shifted by +0.5, so the policy gradient through ``Q``
could not move a policy's bias or scale (issue 31).  The default for continuous actions (``auto`` -> ``none``)
normalises the observations only; ``batch`` keeps the reference's rule (maddpg-pytorch's update-by-update
reference test runs with it).  Here, for every method that takes continuous actions, on the critic call of its
policy update (the SAC methods: the drawn actions and the ``K`` own samples of the baseline; MADDPG/DDPG: the
critic's input in parts, as ``Networks.q_values``): the shift and a halving change ``Q_0`` by more than 10 % of
its spread over a batch of one state by default (and by more than 5 % / 1 % over a batch of many states, whose
spread is mostly the observations'), and the shift by under 1e-3 of it with ``batch``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maac_jax.continuous import normalises_actions
from maac_jax.environment import build_env
from maac_jax.methods import get_method
from maac_jax.methods.maddpg import make_networks

B, K = 256, 4
SAC_METHODS = ("maac", "maac_uniform", "maddpg_sac")
METHODS = SAC_METHODS + ("maddpg", "ddpg")


def setup(method: str, norm: str, states: str = "many"):
    config = get_method(method).make_config(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=2,
                                            episode_length=5, pol_hidden_dim=16, critic_hidden_dim=32,
                                            critic_action_norm=norm)
    env = build_env(config.env, dict(config.env_kwargs), config.episode_length)
    learner = get_method(method).build(config, env)
    state = learner.init(*jax.random.split(jax.random.PRNGKey(3)))
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(B if states == "many" else 1, env.n_agents, env.max_obs_dim))
    obs = jnp.asarray(np.broadcast_to(obs, (B,) + obs.shape[1:]), jnp.float32)  # "one": every row one state
    actions = jnp.asarray(rng.uniform(-0.5, 0.5, size=(B, env.n_agents, 2)), jnp.float32)
    own = jnp.asarray(rng.uniform(-0.5, 0.5, size=(K, B, env.n_agents, 2)), jnp.float32)
    if method in SAC_METHODS:
        critic = learner.networks["critic"]

        def q_of(a, own_samples):  # the policy loss's call: (q [B, A], sample_q [K, B, A])
            q, sample_q, _ = critic.apply({"params": state.critic_params}, obs, a, own_samples=own_samples)
            return np.asarray(q), np.asarray(sample_q)
    else:
        nets = make_networks(config.method, env.obs_dims, 2, centralised=method == "maddpg", continuous=True)

        def q_of(a, own_samples):  # the policy update's critic call: the input in parts
            return np.asarray(nets.q_values(state.critic_params, obs, a)), None
    return q_of, actions, own


def moved(x, agent_axis, how):
    """``x`` with agent 0's actions shifted by +0.5 or halved, in every row."""
    index = (slice(None),) * agent_axis + (0,)
    return x.at[index].add(0.5) if how == "shift" else x.at[index].multiply(0.5)


# Measured at these seeds (mean |change of Q_0| / spread of Q_0 over the batch), default -> reference 'batch':
# one state, shift: 0.68-2.2 -> ~1e-7; one state, halved: 0.21-0.39 -> ~1e-4; many states, shift: 0.074-0.20;
# many states, halved: 0.020-0.058.  With many states the spread is mostly the observations' (a centralised
# critic's 54 normalised observation inputs against one agent's 2 action entries), hence the lower bounds there.
BOUNDS = {("one", "shift"): 0.1, ("one", "scale"): 0.1, ("many", "shift"): 0.05, ("many", "scale"): 0.01}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("states,how", list(BOUNDS))
def test_a_batch_wide_change_of_an_agents_actions_reaches_its_q(method, states, how):
    """``one``: every row of the batch is the same state (the policy gradient at one state, where only the
    actions differ); ``many``: a batch of different states."""
    q_of, actions, own = setup(method, "auto", states)
    q, sample_q = q_of(actions, own)
    q2, _ = q_of(moved(actions, 1, how), own)
    change, spread = np.mean(np.abs(q2[:, 0] - q[:, 0])), q[:, 0].std()
    assert change > BOUNDS[states, how] * spread, (change / spread, BOUNDS[states, how])
    if sample_q is not None:  # the baseline's own samples too
        _, sample_q2 = q_of(actions, moved(own, 2, how))
        change = np.mean(np.abs(sample_q2[..., 0] - sample_q[..., 0]))
        assert change > BOUNDS[states, how] * sample_q[..., 0].std()


@pytest.mark.parametrize("method", METHODS)
def test_the_reference_batch_norm_of_the_actions_hides_that_change(method):
    """``critic_action_norm='batch'``: the reference codes' rule, under which the shift leaves ``Q_0`` where it
    was (what the default replaced; the issue's measurement: under 1e-3 of the spread)."""
    for states in ("one", "many"):
        q_of, actions, own = setup(method, "batch", states)
        q, _ = q_of(actions, own)
        q2, _ = q_of(moved(actions, 1, "shift"), own)
        assert np.max(np.abs(q2[:, 0] - q[:, 0])) < 1e-3 * q[:, 0].std()


def test_the_setting_resolves_per_action_kind_and_refuses_none_for_discrete_actions():
    m = get_method("maac").config_class
    assert normalises_actions(m(), continuous=False) and not normalises_actions(m(), continuous=True)
    assert normalises_actions(m(critic_action_norm="batch"), continuous=True)
    with pytest.raises(ValueError, match=r"^critic_action_norm 'none' is for continuous actions"):
        normalises_actions(m(critic_action_norm="none"), continuous=False)
    with pytest.raises(ValueError, match=r"^critic_action_norm must be one of auto, batch, none, got 'bn'$"):
        get_method("maddpg").config_class(critic_action_norm="bn")
    config = get_method("maddpg").make_config(env="rover_tower", n_rollouts=2, episode_length=5,
                                              critic_action_norm="none")
    env = build_env(config.env, dict(config.env_kwargs), config.episode_length)
    with pytest.raises(ValueError, match="'none' is for continuous actions"):
        get_method("maddpg").build(config, env)


@pytest.mark.parametrize("method", METHODS)
def test_a_config_saved_before_the_setting_existed_reads_as_the_rule_it_ran_with(method):
    """A ``config.json`` (or a checkpoint's) written before ``critic_action_norm`` existed ran with the batch norm
    over the actions: it is read as ``batch``, so a continuous run resumes or evaluates with the critic it
    trained; a saved value is read as it is."""
    from maac_jax.methods import config_from_dict

    config = get_method(method).make_config(env="coop_nav", env_kwargs={"continuous": True}, n_rollouts=2,
                                            episode_length=5)
    saved = config.to_dict()
    assert saved["method"]["critic_action_norm"] == "auto"
    assert config_from_dict(saved) == config
    del saved["method"]["critic_action_norm"]
    assert config_from_dict(saved).method.critic_action_norm == "batch"
