"""tools/rewrite_tests.py: the assertion-rewritten bytecode it writes is the cache pytest reads where it may not write."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "rewrite_tests.py"


def run_tool(*args: str) -> str:
    done = subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


def run_pytest(test_file: Path, debug_log: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--debug={debug_log}", str(test_file)],
                          cwd=test_file.parent, env=env, capture_output=True, text=True, timeout=120)


def test_pytest_reads_what_it_wrote_and_reports_the_asserts_as_its_own_rewrite_would(tmp_path: Path) -> None:
    test_file = tmp_path / "test_sample.py"
    test_file.write_text("def test_lists():\n    got = [1, 2]\n    assert got == [1, 3]\n")
    assert "1 of 1 test modules rewritten" in run_tool(str(tmp_path))
    assert list((tmp_path / "__pycache__").glob("test_sample.*-pytest-*.pyc"))
    assert "0 of 1 test modules rewritten" in run_tool(str(tmp_path))  # up to date: left alone

    done = run_pytest(test_file, tmp_path / "debug.log")
    assert done.returncode == 1, done.stdout + done.stderr
    assert "At index 1 diff: 2 != 3" in done.stdout, done.stdout  # the introspected report of a rewritten assert
    assert f"found cached rewritten pyc for {test_file}" in (tmp_path / "debug.log").read_text()

    test_file.write_text("def test_lists():\n    got = [1, 3]\n    assert got == [1, 3]\n")  # a changed source: stale cache
    assert "1 of 1 test modules rewritten" in run_tool(str(tmp_path))
    assert run_pytest(test_file, tmp_path / "debug2.log").returncode == 0


def test_a_missing_folder_is_named() -> None:
    done = subprocess.run([sys.executable, str(TOOL), "/nonexistent/tests"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "/nonexistent/tests is not a folder" in done.stderr
