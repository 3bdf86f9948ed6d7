"""The two-core run's units (tests/conftest.py ``SPREAD``): every test named there exists in
its file (a renamed test would silently go back to its file's worker), and a node id maps to
its own unit only when its test is named."""

from __future__ import annotations

import re
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _conftest(pytestconfig):
    return pytestconfig.pluginmanager.get_plugin(str(HERE / "conftest.py"))


def test_every_spread_test_is_a_test_of_its_file(pytestconfig):
    spread = _conftest(pytestconfig).SPREAD
    for file, names in spread.items():
        source = (HERE / file).read_text(encoding="utf-8")
        for name in names:
            assert re.search(rf"^def {name}\(", source, re.M), (file, name)


def test_a_named_test_is_a_unit_of_its_own_and_the_rest_stay_with_their_file(pytestconfig):
    spread_unit = _conftest(pytestconfig).spread_unit
    own = "tests/test_study.py::test_studies_of_other_seeds_complete[9]"
    assert spread_unit(own) == own
    assert spread_unit("tests/test_study.py::test_wilson_interval_reference_values") is None
    assert spread_unit("tests/test_other.py::test_studies_of_other_seeds_complete[9]") is None
