"""The package reads in short functions: none over 80 lines (a long function is split along its own seams)."""

import ast
from pathlib import Path

import schedcp_cli

MAX_FUNCTION_LINES = 80


def test_no_function_in_the_package_is_over_80_lines():
    root = Path(schedcp_cli.__file__).parent
    long = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, long
    assert len(list(root.rglob("*.py"))) > 50  # the walk saw the package
