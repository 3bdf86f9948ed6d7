"""``spine-nav robot ik|fk|default``: the JSON contract, negative values, errors."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from robot.formats import load_robot
from workflow.cli import join_negative_values, main


def run(capsys, *argv) -> tuple[int, dict | None, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, (json.loads(out) if code == 0 and out.strip().startswith("{") else None), err


def test_ik_answers_the_contract(capsys):
    code, data, _ = run(capsys, "robot", "ik", "--pose", "-3,0,5,0,10,0")
    assert code == 0
    assert set(data) == {"pose", "legs_mm", "iterations", "limits"}
    assert set(data["pose"]) == {"x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"}
    assert data["pose"]["x_mm"] == pytest.approx(-3.0)
    assert data["pose"]["beta_deg"] == pytest.approx(10.0)
    assert len(data["legs_mm"]) == 6 and data["iterations"] == 0
    assert data["limits"] == {"ok": True, "violations": []}


def test_both_negative_value_spellings(capsys):
    _, a, _ = run(capsys, "robot", "ik", "--pose", "-3,-1,5,-2,10,0")
    _, b, _ = run(capsys, "robot", "ik", "--pose=-3,-1,5,-2,10,0")
    assert a == b
    assert join_negative_values(["--legs", "-1,2"]) == ["--legs=-1,2"]


def test_fk_inverts_ik(capsys):
    _, ik, _ = run(capsys, "robot", "ik", "--pose", "4,-6,3,5,-8,2")
    legs = ",".join(repr(v) for v in ik["legs_mm"])
    code, fk, _ = run(capsys, "robot", "fk", "--legs", legs)
    assert code == 0
    for key in ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"):
        assert fk["pose"][key] == pytest.approx(ik["pose"][key], abs=1e-9)
    assert 1 <= fk["iterations"] <= 4
    np.testing.assert_allclose(fk["legs_mm"], ik["legs_mm"])


def test_pose_outside_a_limit_is_still_answered(capsys):
    code, data, _ = run(capsys, "robot", "ik", "--pose", "0,0,0,0,25,0")
    assert code == 0 and data["limits"]["ok"] is False
    assert {"name": "beta_deg", "value": pytest.approx(25.0), "bound": 20.0} in data["limits"][
        "violations"
    ]


def test_fk_that_cannot_converge_exits_nonzero(capsys):
    code, _, err = run(capsys, "robot", "fk", "--legs", "100,100,100,100,100,-100")
    assert code != 0
    assert "no platform pose" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["robot", "ik", "--pose", "1,2,3"], "6 comma-separated numbers"),
        (["robot", "ik", "--pose", "1,2,3,a,5,6"], "6 comma-separated numbers"),
        (["robot", "ik", "--pose", "nan,0,0,0,0,0"], "finite"),
        (["robot", "fk", "--legs", "inf,0,0,0,0,0"], "finite"),
        (["robot", "fk", "--legs", "-500,0,0,0,0,0"], "positive length"),
        (["robot", "ik", "--robot", "/no/such.json", "--pose", "0,0,0,0,0,0"], "readable"),
    ],
)
def test_bad_input_is_one_line(capsys, argv, needle):
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1


def test_default_robot_file_and_robot_option(capsys, tmp_path):
    path = tmp_path / "r.json"
    assert main(["robot", "default", "--out", str(path)]) == 0
    capsys.readouterr()
    assert load_robot(path).name.startswith("spine-nav default")
    _, with_file, _ = run(capsys, "robot", "ik", "--robot", str(path), "--pose", "1,2,3,4,5,6")
    _, without, _ = run(capsys, "robot", "ik", "--pose", "1,2,3,4,5,6")
    np.testing.assert_allclose(with_file["legs_mm"], without["legs_mm"], atol=1e-9)


def test_console_entry_point_runs():
    out = subprocess.run(
        [sys.executable, "-m", "workflow.cli", "robot", "ik", "--pose", "-1,0,0,0,0,0"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(out.stdout)["pose"]["x_mm"] == pytest.approx(-1.0)


@pytest.mark.parametrize(
    ("argv", "absent"),
    [
        (["--help"], ("numpy", "workflow.cli.guidance", "open3d")),
        (["robot", "ik", "--pose", "1,0,0,0,0,0"], ("open3d", "matplotlib", "trimesh", "sklearn")),
        (["robot", "fk", "--legs", "1,0,0,0,0,0"], ("open3d", "matplotlib", "trimesh", "sklearn")),
    ],
)
def test_commands_import_only_what_they_need(argv, absent):
    """Lazy sub-command loading: what a command never needs is never imported."""
    code = (
        "import sys, contextlib, io\n"
        "from workflow.cli import main\n"
        "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        f"    main({argv!r})\n"
        f"print([m for m in {absent!r} if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"
