"""Command-line experiments: ``python -m experiments.ctc``, ``.rover_tower``, ``.coop_nav``, ``.evaluate``."""
