"""``python tests/pause_driver.py POINT[:K] FLAG_FILE ARGS...``: ``python -m experiments.coop_nav ARGS`` with a pause.

The host loop's ``on_event`` callback (:data:`maac_jax.runner.EVENTS`) writes
``FLAG_FILE`` the K-th time (default the first) the loop reaches ``POINT``
and, except at ``compile`` (whose compilation is the long part), waits there
(up to 300 s: the test may be starved on a loaded machine) until a stop is
requested, so that a test's signal lands while a chunk is computing or a save
is writing (``tests/test_signals.py``).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path


def main() -> int:
    from experiments._early_signals import install

    install()  # as the script does, before the slow imports
    from experiments import coop_nav
    from experiments.common import main as train_main
    from maac_jax.stopping import stop_requested

    point, _, nth = sys.argv[1].partition(":")
    flag, args, seen = Path(sys.argv[2]), sys.argv[3:], {"n": 0}

    def on_event(name: str) -> None:
        if name != point:
            return
        seen["n"] += 1
        if seen["n"] != int(nth or 1):
            return
        flag.write_text(name)
        deadline = time.time() + 300
        while name != "compile" and not stop_requested() and time.time() < deadline:
            time.sleep(0.01)

    return train_main("coop_nav", coop_nav.__doc__, args, env_options=getattr(coop_nav, "_env_options", None),
                      on_event=on_event)


if __name__ == "__main__":
    sys.exit(main())
