"""Presets: the paper's settings, or settings measured per environment family.

``paper`` is every method's own defaults (its config class: the MAAC
authors' code for MAAC and the SAC baselines, maddpg-pytorch's for MADDPG
and DDPG, the COMA paper's for COMA).  ``tuned`` changes some of them to the
values that sweeps on this project measured best for a *family* of
environments (:data:`TUNED`, each entry naming the runs that chose it; the
table is ``docs/presets.md``).  A family is a group of environments and the
kind of their actions:

- ``paper``: the MAAC paper's tasks (``ctc``, ``rover_tower``, ``coop_nav``),
  discrete actions; ``paper-continuous``: the same with ``--continuous``;
- ``jaxmarl-mpe``: JaxMARL's MPE tasks (``jaxmarl:MPE_*``; discrete actions,
  the only kind :mod:`envs_jax.jaxmarl` takes there);
- ``smax``: JaxMARL's SMAX (``SMAX``, ``HeuristicEnemySMAX``,
  ``LearnedPolicyEnemySMAX``, any map);
- ``mabrax``: multi-agent brax (``ant_4x2``, ``halfcheetah_6x1``, ...);
- ``other``: any other environment (no tuned settings).

Which preset a run gets when none is named (:func:`default_preset`): the
paper's tasks keep the paper's settings (``python -m experiments.ctc`` is the
paper's experiment); any other environment gets ``tuned`` where its family
has measured settings for the method, else ``paper``.  Naming ``tuned``
where nothing was measured for the method and family is refused in one line.
"""
from __future__ import annotations

import dataclasses

import envs_jax
from envs_jax.jaxmarl import MABRAX_FAMILY, SMAX_FAMILY
from maac_jax.config import ENVS

PRESETS = ("paper", "tuned")
PAPER_TASKS = ENVS  # the MAAC paper's tasks
FAMILIES = ("paper", "paper-continuous", "jaxmarl-mpe", "smax", "mabrax", "other")


@dataclasses.dataclass(frozen=True)
class Tuned:
    """One family's measured settings for one method.

    Attributes:
      fields: flat config fields (shared or the method's own) and their values.
      source: the runs that chose them (a section of ``results/README.md``).
    """

    fields: dict
    source: str


# The Rover-Tower ablation (issue 21): MAAC over tau x learning rates x gamma (2 seeds, 2,880 episodes) and then
# 12 update iterations at the grid's best; the same settings were best of those tried on Cooperative Navigation.
_PAPER_ABLATION = ("results/README.md, 'Rover-Tower ablation' (results/rover_tower_ablation/maac_grid, "
                   "maac_num_updates_12, maac_coop_nav, maac_coop_nav_num_updates_12): 97.4 +- 1.7 against the "
                   "paper's settings' 6.2 +- 0.1 on Rover-Tower, -51.2 +- 0.9 against -63.8 +- 0.6 on "
                   "Cooperative Navigation, episodes 2,401-2,880, 2 seeds")

# Two compiled sweeps of MAAC on JaxMARL's MPE spread (issue 31 item 5), 2 seeds, 3,000 episodes (75,000 steps).
_MPE_SWEEP = ("results/README.md, 'JaxMARL MPE: MAAC's settings measured' (results/jaxmarl_mpe_presets): "
              "-15.19 against the paper's settings' -22.60 on MPE_simple_spread_v3, episodes 2,701-3,000, 2 seeds "
              "(a grid of tau x learning rates x reward scale at 4 update iterations, then gamma x reward scale at 12)")

# MAAC's MPE choice against their own (paper) settings, one program per method (experiments.compare), 2 seeds x 3,000
# episodes: the only alternative measured for them.
_MPE_SAC_BASELINES = ("results/README.md, 'JaxMARL MPE: MAAC's settings measured' (results/jaxmarl_mpe_presets/"
                      "sac_baselines_{method}): MAAC's chosen settings against the method's own on "
                      "MPE_simple_spread_v3, {tuned} against {paper}, episodes 2,701-3,000, 2 seeds")
_MPE_BEST = dict(tau=0.01, pi_lr=0.01, q_lr=0.01, gamma=0.95, num_updates=12)

# family -> method -> its measured settings.
TUNED: dict[str, dict[str, Tuned]] = {
    "paper": {
        "maac": Tuned(dict(tau=0.01, pi_lr=0.01, q_lr=0.01, gamma=0.95, num_updates=12), _PAPER_ABLATION),
    },
    "jaxmarl-mpe": {
        "maac": Tuned(dict(_MPE_BEST), _MPE_SWEEP),
        "maac_uniform": Tuned(dict(_MPE_BEST), _MPE_SAC_BASELINES.format(method="maac_uniform", tuned="-15.82 +- 0.07",
                                                                         paper="-23.35 +- 0.81")),
        "maddpg_sac": Tuned(dict(_MPE_BEST), _MPE_SAC_BASELINES.format(method="maddpg_sac", tuned="-16.92 +- 0.16",
                                                                       paper="-23.63 +- 1.34")),
    },
}


def family_of(env: str, env_kwargs=()) -> str:
    """The family of ``env`` with keywords ``env_kwargs`` (see the module's docstring)."""
    kwargs = dict(env_kwargs)
    if env in PAPER_TASKS:
        return "paper-continuous" if kwargs.get("continuous") else "paper"
    if envs_jax.is_jaxmarl(env):
        name = env[len(envs_jax.JAXMARL_PREFIX):]
        if name in SMAX_FAMILY:
            return "smax"
        if name in MABRAX_FAMILY:
            return "mabrax"
        if name.startswith("MPE_"):
            return "jaxmarl-mpe"
    return "other"


def family_continuous(env: str, env_kwargs=()) -> bool:
    """Whether ``env``'s family has continuous actions (its tuned settings are for that kind)."""
    return family_of(env, env_kwargs) in ("paper-continuous", "mabrax")


def tuned_for(method: str, env: str, env_kwargs=()) -> Tuned | None:
    """The measured settings of ``method`` on ``env``'s family, or ``None`` where none were measured."""
    return TUNED.get(family_of(env, env_kwargs), {}).get(method)


def default_preset(method: str, env: str, env_kwargs=()) -> str:
    """The preset a run of ``method`` on ``env`` gets when none is named (see the module's docstring)."""
    if env in PAPER_TASKS:
        return "paper"
    return "tuned" if tuned_for(method, env, env_kwargs) is not None else "paper"


def preset_fields(preset: str | None, method: str, env: str, env_kwargs=()) -> dict:
    """The flat fields ``preset`` (``None``: :func:`default_preset`) sets for ``method`` on ``env``;
    ``ValueError`` for an unknown preset or ``tuned`` where nothing was measured."""
    if preset is None:
        preset = default_preset(method, env, env_kwargs)
    if preset not in PRESETS:
        raise ValueError(f"preset: unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    if preset == "paper":
        return {}
    tuned = tuned_for(method, env, env_kwargs)
    if tuned is None:
        family = family_of(env, env_kwargs)
        have = sorted(TUNED.get(family, {}))
        raise ValueError(f"preset tuned: no settings of {method} were measured on the {family} family ({env}); "
                         + (f"tuned there: {', '.join(have)}" if have else "none of its methods is tuned yet")
                         + " (docs/presets.md); --preset paper gives the method's own defaults")
    return dict(tuned.fields)


def describe(preset: str | None, method: str, env: str, env_kwargs=()) -> str:
    """One line: the preset that applies to ``method`` on ``env`` and what it sets (for ``--help``)."""
    chosen = preset or default_preset(method, env, env_kwargs)
    family = family_of(env, env_kwargs)
    how = "named" if preset else "the default here"
    if chosen == "paper":
        tuned = tuned_for(method, env, env_kwargs)
        alt = (f"; --preset tuned sets {_words(tuned.fields)}" if tuned is not None
               else f"; no tuned settings of {method} on this family")
        return f"preset paper ({how}; family {family}): the method's own defaults{alt}"
    return f"preset tuned ({how}; family {family}): {_words(preset_fields('tuned', method, env, env_kwargs))}"


def _words(fields: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in fields.items())
