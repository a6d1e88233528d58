"""The pinned tiny runs of the methods outside ``ONE_OF_EACH_KIND`` reproduce their records, and the record
comparison itself (``tests/pinned_runs.py``): bit for bit on the recording's machine, to a tolerance that
catches a 1e-4 change elsewhere.

(MAAC's, MADDPG's and COMA's runs are checked by ``tests/test_methods.py``'s host-loop test, which trains the
same run interrupted and resumed; the whole of that file's contract for the other methods runs under the
``extended`` marker, so their pinned runs are here, one program each.)

The records (``tests/data/pinned``, made by ``python tests/pinned_runs.py``
before the redesign of issue 18) are the numbers of the code as it was; any
change to a method's maths, its initialisation streams or the trainer's
schedule changes them.  Recorded at the suite's XLA flags (``tests/xla_flags.py``); on another processor,
jaxlib or flags they are compared to the tolerance (``pinned_runs.comparison`` says which, and the suite's
summary prints it in one line).
"""
from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pinned_runs
from maac_jax.methods import METHODS
from pinned_runs import (DATA, ONE_OF_EACH_KIND, array_differences, assert_matches_record, comparison, read_rows,
                         row_differences, tiny_run)


@pytest.mark.parametrize("method", [m for m in METHODS if m not in ONE_OF_EACH_KIND])
def test_pinned_tiny_run_is_reproduced(method, tmp_path):
    rows, state = tiny_run(method, tmp_path / "run")
    assert_matches_record(method, rows, state)


def recorded(method: str):
    with np.load(DATA / f"{method}.npz") as f:
        arrays = {k: f[k] for k in f.files}
    return read_rows(DATA / f"{method}.csv"), arrays


def scaled(rows: list[dict], factor: float, column: str | None = None, row: int | None = None) -> list[dict]:
    """``rows`` with the float cells (of ``column`` / ``row`` only, if given) multiplied by ``factor``."""
    out = copy.deepcopy(rows)
    for i, r in enumerate(out):
        for c, v in r.items():
            if (column in (None, c)) and (row in (None, i)) and "." in v and v != "nan":
                r[c] = repr(float(v) * factor)
    return out


@pytest.mark.parametrize("method", ["maac", "maddpg", "coma"])
def test_the_record_equals_itself_and_its_npz_is_its_digest(method):
    rows, arrays = recorded(method)
    assert row_differences(rows, rows) == [] and array_differences(arrays, arrays) == []
    # the stored arrays are the state whose digest the bit-for-bit comparison checks
    assert_matches_record(method, rows, arrays, how="bit for bit")
    assert_matches_record(method, rows, arrays, how="tolerance")


def test_a_record_perturbed_by_1e4_fails_the_tolerance_and_by_1e7_passes_it():
    rows, arrays = recorded("maac")
    assert row_differences(scaled(rows, 1 + 1e-7), rows) == []  # rounding-sized: within the tolerance
    assert len(row_differences(scaled(rows, 1 + 1e-4), rows)) > 10  # every float column
    one = row_differences(scaled(rows, 1 + 1e-4, column="critic_loss", row=5), rows)  # a single cell
    assert len(one) == 1 and one[0].startswith("critic_loss: 1 of 6 values beyond the tolerance"), one  # 2 NaNs
    # the absolute floor: a value near zero may move by up to 1e-6 of its column's largest magnitude
    column = "policy_loss_agent0"
    values = np.array([float(r[column]) for r in rows])
    row = int(np.nanargmin(np.abs(values)))
    scale = np.nanmax(np.abs(values))
    for shift, ok in [(0.5 * pinned_runs.FLOOR * scale, True), (2 * pinned_runs.FLOOR * scale + 2e-5 * abs(values[row]), False)]:
        moved = copy.deepcopy(rows)
        moved[row][column] = repr(float(values[row] + shift))
        assert (row_differences(moved, rows) == []) == ok, (shift, values[row], scale)
    # integers (counts) and NaN (no update yet) exactly
    bad = copy.deepcopy(rows)
    bad[3]["n_updates"] = str(int(bad[3]["n_updates"]) + 1)
    assert row_differences(bad, rows) == [f"n_updates, row 3: {bad[3]['n_updates']} != recorded "
                                          f"{rows[3]['n_updates']} (an integer)"]
    nan_row = next(i for i, r in enumerate(rows) if r["critic_loss"] == "nan")
    bad = copy.deepcopy(rows)
    bad[nan_row]["critic_loss"] = "0.0"
    assert row_differences(bad, rows) == ["critic_loss: NaN at other places than recorded"]
    assert row_differences(rows[:-1], rows)  # a missing row

    # a state array as a whole: within 1e-5 of its norm
    name, big = max(((k, v) for k, v in arrays.items() if v.dtype == np.float32), key=lambda kv: kv[1].size)
    perturbed = dict(arrays)
    perturbed[name] = big * np.float32(1 + 1e-6)
    assert array_differences(perturbed, arrays) == []
    perturbed[name] = big * np.float32(1 + 1e-4)
    (problem,) = array_differences(perturbed, arrays)
    assert problem.startswith(f"{name}: differs by 0.0001 of the recorded array's norm (tolerance 1e-05)"), problem
    perturbed[name] = big.copy()
    i = int(np.argmax(np.abs(big)))
    perturbed[name].flat[i] += np.float32(2e-5 * np.linalg.norm(big))  # one value, by 2e-5 of the norm
    (problem,) = array_differences(perturbed, arrays)
    assert problem.startswith(f"{name}: differs by 2e-05 of the recorded array's norm"), problem
    # a compensated sum's compensation term holds rounding errors: it may move by what its sum may
    (comp,) = [k for k in arrays if k.endswith("stats.s1_c")]
    total = arrays[comp[:-2]]
    moved = dict(arrays)
    moved[comp] = arrays[comp] + np.float32(0.5e-5 * np.abs(total).max()) * np.sign(total)
    assert array_differences(moved, arrays) == []
    moved[comp] = arrays[comp] + np.float32(2e-5 * np.linalg.norm(total)) * (np.abs(total) == np.abs(total).max())
    assert [p.split(":")[0] for p in array_differences(moved, arrays)] == [comp]
    nan = dict(arrays)
    nan[name] = big.copy()
    nan[name].flat[0] = np.nan
    assert array_differences(nan, arrays) == [f"{name}: NaN at other places than recorded"]
    key = next(k for k, v in arrays.items() if v.dtype == np.uint32)  # a random key: exactly
    perturbed = dict(arrays)
    perturbed[key] = arrays[key] ^ np.uint32(1)
    assert array_differences(perturbed, arrays) == [f"{key}: {arrays[key].size} of {arrays[key].size} values "
                                                    f"differ (a uint32 array, compared exactly)"]


def test_the_state_comparison_does_not_depend_on_the_pytree_arrangement():
    _, arrays = recorded("coma")
    moved = {("." + k.replace(".learner", ".moved")): v for k, v in arrays.items()}
    assert array_differences(moved, arrays) == []
    fewer = dict(moved)
    gone = next(iter(fewer))
    del fewer[gone]
    assert array_differences(fewer, arrays) != []
    assert array_differences(moved | {".extra": np.zeros(3)}, arrays) == [".extra: an array the record does not have"]


def test_bit_for_bit_only_on_the_recording_machine(monkeypatch):
    rows, arrays = recorded("maddpg")
    nudged = scaled(rows, 1 + 1e-7, column="critic_loss", row=5)
    assert_matches_record("maddpg", nudged, arrays, how="tolerance")
    with pytest.raises(AssertionError, match="differ from the pinned run's text.*within it"):
        assert_matches_record("maddpg", nudged, arrays, how="bit for bit")

    identity = json.loads((DATA / "machine.json").read_text())["maddpg"]
    environ = {"XLA_FLAGS": " ".join(identity["xla_flags"])}
    monkeypatch.setattr(pinned_runs, "machine_identity", lambda environ=None: copy.deepcopy(identity))
    how, line = comparison("maddpg", environ)
    assert how == "bit for bit" and line.startswith("pinned runs compared bit for bit: this machine is the recording's")
    how, line = comparison("maddpg", {**environ, "MAAC_PINNED_COMPARISON": "tolerance"})
    assert how == "tolerance" and line.endswith("MAAC_PINNED_COMPARISON=tolerance")
    with pytest.raises(ValueError, match="MAAC_PINNED_COMPARISON='bits': the only value is 'tolerance'"):
        comparison("maddpg", {**environ, "MAAC_PINNED_COMPARISON": "bits"})
    for field, value in [("isa", identity["isa"] + ["avx512f"]), ("model", "17"), ("jaxlib", "0.0.1")]:
        other = copy.deepcopy(identity) | {field: value}
        monkeypatch.setattr(pinned_runs, "machine_identity", lambda environ=None, o=other: copy.deepcopy(o))
        how, line = comparison("maddpg", environ)
        assert how == "tolerance" and line.endswith(f"in {field}") and "rtol 1e-05" in line, line
        assert "\n" not in line


def test_the_real_identity_names_this_processor_and_the_flags():
    here = pinned_runs.machine_identity({"XLA_FLAGS": "--b=1 --a=2"})
    assert here["xla_flags"] == ["--a=2", "--b=1"]
    if Path("/proc/cpuinfo").exists():
        assert here["vendor"] and here["cpu_family"] and here["isa"]


# On another processor: XLA told to use no instructions newer than AVX (no FMA, no AVX2), which rounds
# differently from the recording's build, as another CPU does; the pinned run must then hold to the tolerance.
SCRIPT = """
import sys
sys.path.insert(0, sys.argv[2])
import pinned_runs
from pathlib import Path
how, line = pinned_runs.comparison(sys.argv[3])
print("HOW", how)
rows, state = pinned_runs.tiny_run(sys.argv[3], Path(sys.argv[1]) / "run")
exact = rows == pinned_runs.read_rows(pinned_runs.DATA / f"{sys.argv[3]}.csv")
print("EXACT", exact)
pinned_runs.assert_matches_record(sys.argv[3], rows, state)
print("OK")
"""


def test_a_run_built_for_an_older_instruction_set_holds_to_the_tolerance(tmp_path):
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_max_isa=AVX".strip(),
               JAX_PLATFORMS="cpu")
    tests = Path(__file__).parent
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(tests), "coma"], env=env,
                          cwd=tests.parent, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert "HOW tolerance" in lines and "OK" in lines
    assert "EXACT False" in lines  # it did round differently: the tolerance, not luck, made it pass
