"""Functions a newcomer can read (issue 37 item 2): none in the product over 60 lines, none in
the command layer (``workflow/cli/``) over 40. A function's length is its body's lines,
its docstring left out (nested functions count inside their parent too)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("common", "robot", "calibration", "navigation", "phantoms", "workflow")


def body_lines(node: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines from the first statement after the docstring to the function's last line."""
    first = node.body[0]
    docstring = isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
    start = (
        first.end_lineno + 1 if docstring and isinstance(first.value.value, str) else first.lineno
    )
    return node.end_lineno - start + 1


def long_functions(folder: Path, limit: int) -> dict[str, int]:
    """``path:function`` -> body lines, for each function under ``folder`` over ``limit``."""
    found = {}
    for path in sorted(folder.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            is_function = isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            if is_function and (n := body_lines(node)) > limit:
                where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
                found[f"{where}:{node.name}"] = n
    return found


@pytest.mark.parametrize("room", PRODUCT)
def test_no_product_function_is_over_60_lines(room):
    assert long_functions(ROOT / room, 60) == {}


def test_no_command_layer_function_is_over_40_lines():
    assert long_functions(ROOT / "workflow" / "cli", 40) == {}


def test_the_count_sees_a_long_function_and_leaves_out_its_docstring(tmp_path):
    body = "\n".join(f"    x{k} = {k}" for k in range(41))
    (tmp_path / "m.py").write_text(f'def f():\n    """Doc\n    string."""\n{body}\n')
    assert list(long_functions(tmp_path, 40).values()) == [41]
    assert long_functions(tmp_path, 41) == {}
