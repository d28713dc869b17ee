"""Write pytest's assertion-rewritten bytecode of the test modules before the run, once, on every core.

pytest rewrites the asserts of every test module it imports and caches the result beside it
(`__pycache__/<module>.<tag>-pytest-<version>.pyc`, checked against the source's hash), but not where
PYTHONDONTWRITEBYTECODE is set, as in CI's images: there every xdist worker, each of which collects the whole suite,
rewrote all the test modules itself. This writes the cache pytest itself reads, with pytest's own rewrite.

pytest has no public interface for it, so this uses its `_pytest.assertion.rewrite` helpers; where they are
missing or changed it writes nothing, says so, and exits 0: the workers rewrite as before. A cached file that is
up to date is left alone. The one setting that changes the rewritten code, `enable_assertion_pass_hook`, is
off here (it is read from pyproject.toml; where it is on, nothing is written).

Usage: python tools/rewrite_tests.py [TEST_DIR ...]   (default: tests)
"""

from __future__ import annotations

import os
import sys
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class _Quiet:
    """What `_write_pyc` needs of pytest's assertion state: somewhere to trace a failure to."""

    @staticmethod
    def trace(message: str) -> None:
        pass


def rewrite(path: str) -> bool:
    """Write path's rewritten pyc where pytest looks for it; False where an up-to-date one was there already."""
    from _pytest.assertion import rewrite as rw

    source = Path(path)
    pyc = rw.get_cache_dir(source) / (source.name[:-3] + rw.PYC_TAIL)
    if rw._read_pyc(source, pyc) is not None:
        return False
    source_hash, code = rw._rewrite_test(source, None)  # type: ignore[arg-type]  (None: the defaults of every setting)
    pyc.parent.mkdir(exist_ok=True)
    return bool(rw._write_pyc(_Quiet(), code, source_hash, pyc))  # type: ignore[arg-type]


def test_modules(dirs: list[Path]) -> list[Path]:
    """The files pytest's default `python_files` and conftest.py name, under the given folders."""
    found: set[Path] = set()
    for d in dirs:
        for pattern in ("test_*.py", "*_test.py", "conftest.py"):
            found.update(p for p in d.rglob(pattern) if "__pycache__" not in p.parts)
    return sorted(found)


def pass_hook_enabled() -> bool:
    ini = tomllib.loads((ROOT / "pyproject.toml").read_text()).get("tool", {}).get("pytest", {}).get("ini_options", {})
    return str(ini.get("enable_assertion_pass_hook", "false")).lower() in ("1", "true", "yes")


def main(argv: list[str]) -> int:
    dirs = [Path(a) for a in argv] or [ROOT / "tests"]
    for d in dirs:
        if not d.is_dir():
            print(f"rewrite_tests: {d} is not a folder", file=sys.stderr)
            return 2
    if pass_hook_enabled():
        print("rewrite_tests: enable_assertion_pass_hook is on in pyproject.toml; nothing written")
        return 0
    try:
        from _pytest.assertion import rewrite as rw

        for name in ("get_cache_dir", "PYC_TAIL", "_read_pyc", "_rewrite_test", "_write_pyc"):
            getattr(rw, name)
    except (ImportError, AttributeError) as err:
        print(f"rewrite_tests: this pytest lacks what it uses ({err}); nothing written, the workers rewrite as before")
        return 0
    files = [str(p) for p in test_modules(dirs)]
    workers = max(1, min(len(files), len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))
    try:
        with ProcessPoolExecutor(workers) as pool:
            written = sum(pool.map(rewrite, files, chunksize=4))
    except (TypeError, ValueError, OSError, SyntaxError) as err:
        print(f"rewrite_tests: rewriting failed ({type(err).__name__}: {err}); the workers rewrite as before")
        return 0
    print(f"rewrite_tests: {written} of {len(files)} test modules rewritten ahead of the run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
