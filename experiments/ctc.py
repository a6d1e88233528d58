"""MAAC on Cooperative Treasure Collection: ``python -m experiments.ctc``.

Defaults are the paper's setup (8 agents, 50,000 episodes of 100 steps, 12
rollouts); ``--n-agents 4|12`` selects the paper's other sizes and
``16|32|64`` the many-agent ones (3 collectors per deposit, see
``envs_jax.ctc.PRESETS``).  Large sizes need a smaller ``--buffer-size`` or
``--buffer-dtype bfloat16`` (the memory check says by how much).
"""
import sys

if __name__ == "__main__":  # before the slow imports: a signal meanwhile requests a stop
    from experiments._early_signals import install

    install()

from envs_jax.ctc import PRESETS  # noqa: E402
from experiments.common import add_continuous_option, main  # noqa: E402


def _env_options(parser):
    sizes = ", ".join(f"{n} ({c}+{d})" for n, (c, d) in sorted(PRESETS.items()))
    parser.add_argument("--n-agents", type=int, default=8, choices=sorted(PRESETS),
                        help=f"CTC preset, agents (collectors + deposits): {sizes}")
    continuous = add_continuous_option(parser)
    return lambda args: {"n_agents": args.n_agents, **continuous(args)}


if __name__ == "__main__":
    sys.exit(main("ctc", __doc__, env_options=_env_options))
