"""MAAC on Rover-Tower: ``python -m experiments.rover_tower``.

Defaults are the paper's setup (4 rover-tower pairs, 6 landmarks, episodes of
25 steps, 12 rollouts, 50,000 episodes).  ``--n-pairs 8|16|32`` are the
many-agent sizes (6 landmarks at every size, see ``envs_jax.rover_tower``);
large sizes may need a smaller ``--buffer-size`` or ``--buffer-dtype
bfloat16`` (the memory check says by how much).
"""
import sys

if __name__ == "__main__":  # before the slow imports: a signal meanwhile requests a stop
    from experiments._early_signals import install

    install()

from experiments.common import add_continuous_option, main  # noqa: E402


def _env_options(parser):
    parser.add_argument("--n-pairs", type=int, default=4, help="rover-tower pairs")
    parser.add_argument("--n-landmarks", type=int, default=6, help="landmarks")
    continuous = add_continuous_option(parser)
    return lambda args: {"n_pairs": args.n_pairs, "n_landmarks": args.n_landmarks, **continuous(args)}


if __name__ == "__main__":
    sys.exit(main("rover_tower", __doc__, env_options=_env_options))
