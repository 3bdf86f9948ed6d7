"""The paired-point decisions' mutants, applied by hand, against
``tests/test_paired_point_decisions.py``: each mutant is the module's source with one
replacement (mutmut's mutant of that name, as docs/results.md lists them), loaded in place of
``navigation.registration.paired_points`` in memory (the file is never edited), and the test
module's functions run on it; every mutant must fail at least one.

    .venv/bin/python tests/paired_point_mutants.py
"""

from __future__ import annotations

import importlib
import sys
import types
import warnings
from pathlib import Path

import pytest

NAME = "navigation.registration.paired_points"
TESTS = "test_paired_point_decisions"
KEY = "key=lambda kv: kv[1], default=None"
SWAP = "TOL.swap_fle_factor * fle_mm + 0.2"
BOUND = "np.sqrt(expected2 / 3.0 * q)"
EXPECTED = "[k][None], fle_mm)[0] ** 2 + fle_mm**2"
MUTANTS = (
    ("_target_tres_17 (key=None)", KEY, "key=None, default=None"),
    ("_target_tres_19 (no key)", KEY, "default=None"),
    ("_target_tres (key: the name)", KEY, "key=lambda kv: kv[0], default=None"),
    ("find_swap_2 (- 0.2)", SWAP, SWAP.replace("+ 0.2", "- 0.2")),
    ("find_swap_3 (/ fle)", SWAP, SWAP.replace("* fle", "/ fle")),
    ("find_swap_4 (+ 1.2)", SWAP, SWAP.replace("0.2", "1.2")),
    ("predicted_tre_11 (svd of f + c)", "svd(f - c)", "svd(f + c)"),
    ("predicted_tre_21 (fc = f + c)", "fc = (f - c)", "fc = (f + c)"),
    ("predicted_tre_37 (targets + c)", "(targets) - c)", "(targets) + c)"),
    ("predicted_tre_39 (a fourth axis)", "for k in range(3):\n", "for k in range(4):\n"),
    ("predicted_tre_54 (others of 4)", "j in range(3) if", "j in range(4) if"),
    ("_leave_one_out_23 (chi2, 4 dof)", "p_refuse, 3)", "p_refuse, 4)"),
    ("_leave_one_out_43 (- FLE^2)", EXPECTED, EXPECTED.replace("+ fle", "- fle")),
    ("_leave_one_out_51 (FLE^3)", EXPECTED, EXPECTED.replace("fle_mm**2", "fle_mm**3")),
    ("_leave_one_out_53 (* 3)", BOUND, BOUND.replace("/ 3.0", "* 3.0")),
    ("_leave_one_out_56 (/ 4)", BOUND, BOUND.replace("3.0", "4.0")),
    ("_leave_one_out_57 (/ q)", BOUND, BOUND.replace("* q", "/ q")),
    ("_leave_one_out_58 (TRE^3)", EXPECTED, EXPECTED.replace("** 2", "** 3")),
    ("_leave_one_out_11 (bound None)", "np.full(n, np.inf)", "np.full(n, None)"),
    ("_without_outliers_15 (loo None)", "loo[active] = loo_active", "loo[active] = None"),
    ("_without_outliers_24 (<= 2.0)", "ratio[worst] <= 1.0", "ratio[worst] <= 2.0"),
)


def failures() -> list[str]:
    """The test module's functions (each parametrized case) that fail on the module loaded."""
    sys.modules.pop(TESTS, None)
    tests = importlib.import_module(TESTS)
    failed = []
    for name, fn in vars(tests).items():
        if not name.startswith("test_"):
            continue
        marks = [m for m in getattr(fn, "pytestmark", []) if m.name == "parametrize"]
        for case in marks[0].args[1] if marks else [()]:
            try:
                fn(*case)
            except (Exception, pytest.fail.Exception) as exc:
                failed.append(f"{name}{list(case) if case else ''}: {type(exc).__name__}")
    return failed


def main() -> int:
    sys.path.insert(0, str(Path(__file__).parent))
    original = importlib.import_module(NAME)
    source = Path(original.__file__).read_text()
    assert failures() == [], "the tests fail on the unmutated code"
    survived = 0
    for label, old, new in MUTANTS:
        assert source.count(old) == 1, (label, old)
        mutant = types.ModuleType(NAME)
        mutant.__file__ = original.__file__
        sys.modules[NAME] = mutant
        exec(compile(source.replace(old, new), original.__file__, "exec"), mutant.__dict__)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # sqrt of a negative, mutated
            failed = failures()
        survived += not failed
        print(f"{'killed' if failed else 'SURVIVED':8s} {label}: {', '.join(failed[:2])}")
    sys.modules[NAME] = original
    print(f"{len(MUTANTS) - survived} of {len(MUTANTS)} killed")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
