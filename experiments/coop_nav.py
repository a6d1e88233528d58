"""MAAC on Cooperative Navigation: ``python -m experiments.coop_nav``.

Defaults: 3 agents and 3 landmarks, episodes of 25 steps, 12 rollouts,
50,000 episodes.
"""
import sys

if __name__ == "__main__":  # before the slow imports: a signal meanwhile requests a stop
    from experiments._early_signals import install

    install()

from experiments.common import add_continuous_option, main  # noqa: E402


def _env_options(parser):
    parser.add_argument("--n-agents", type=int, default=3, help="agents (and landmarks)")
    continuous = add_continuous_option(parser)
    return lambda args: {"n_agents": args.n_agents, **continuous(args)}


if __name__ == "__main__":
    sys.exit(main("coop_nav", __doc__, env_options=_env_options))
