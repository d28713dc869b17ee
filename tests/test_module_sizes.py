"""Rooms a newcomer can read: no module of the four rooms over 500 lines, no function over 80.

Run as a script (`python tests/test_module_sizes.py`) it lists the modules and functions over the limits.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("services", "sim_worker", "agent_worker", "api")
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def oversized(root: Path = ROOT) -> list[str]:
    """'path: N lines' for each module over MAX_MODULE_LINES, 'path:line name: N lines' for each long function."""
    out = []
    for room in ROOMS:
        for path in sorted((root / room).rglob("*.py")):
            text = path.read_text()
            rel = path.relative_to(root)
            lines = text.count("\n")
            if lines > MAX_MODULE_LINES:
                out.append(f"{rel}: {lines} lines")
            for node in ast.walk(ast.parse(text, str(rel))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    length = (node.end_lineno or node.lineno) - node.lineno + 1
                    if length > MAX_FUNCTION_LINES:
                        out.append(f"{rel}:{node.lineno} {node.name}: {length} lines")
    return out


def test_no_module_over_500_lines_and_no_function_over_80() -> None:
    assert oversized() == []


def test_the_check_sees_a_long_module_and_a_long_function(tmp_path: Path) -> None:
    long_function = "def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES
    (tmp_path / "api").mkdir()
    (tmp_path / "api" / "big.py").write_text(long_function + "y = 2\n" * MAX_MODULE_LINES)
    assert oversized(tmp_path) == [f"api/big.py: {MAX_FUNCTION_LINES + 1 + MAX_MODULE_LINES} lines",
                                   f"api/big.py:1 f: {MAX_FUNCTION_LINES + 1} lines"]


if __name__ == "__main__":
    print("\n".join(oversized()) or "none over the limits")
