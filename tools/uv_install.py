"""Install the project's packages into a venv with uv, from the package sources pip is configured with.

`make setup` calls this when uv could be installed: uv installs faster than pip (`python bench/bench_setup.py`
measures both from clean clones). uv does not read pip's configuration, so the sources pip
would use on this machine (its config files and PIP_* variables: find-links, index-url, extra-index-url,
constraint, no-index, cert) are passed to uv as arguments. A pip setting this script cannot translate is not
guessed at: it exits with status 3, naming it, and the Makefile installs with pip instead, as it always did.

    python tools/uv_install.py --venv .venv --pip-python python3.11 -- pip -e '.[dev]'
"""

from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

UNTRANSLATABLE = 3

# settings that change only pip's own output or behaviour, not which files it installs
IGNORED = frozenset(
    {
        "timeout",
        "default-timeout",
        "disable-pip-version-check",
        "no-cache-dir",
        "cache-dir",
        "quiet",
        "verbose",
        "progress-bar",
        "root-user-action",
        "no-input",
        "no-color",
        "retries",
        "require-virtualenv",
        "break-system-packages",
        "compile",
        "no-compile",
        "use-feature",
        "user",
    }
)
LISTS = {"find-links": "--find-links", "extra-index-url": "--extra-index-url", "constraint": "--constraint"}
SINGLE = {"index-url": "--index-url"}
FLAGS = {"no-index": "--no-index"}
# pip reads sections in this order, a later one overriding an earlier; the environment is read last
SECTIONS = ("global", "install", ":env:")


class UntranslatableSetting(ValueError):
    """A pip setting that would change what is installed and that this script does not pass to uv."""


def parse_pip_config(listing: str) -> dict[str, str]:
    """The effective install settings from `pip config list` output (lines `section.key='value'`)."""
    by_section: dict[str, dict[str, str]] = {section: {} for section in SECTIONS}
    for line in listing.splitlines():
        if "=" not in line:
            continue
        name, _, raw = line.partition("=")
        section, _, key = name.rpartition(".")
        if section not in by_section:
            continue  # another command's section (e.g. [download])
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError) as error:
            raise UntranslatableSetting(f"pip config line {line!r} could not be read: {error}") from error
        by_section[section][key.replace("_", "-")] = str(value)
    merged: dict[str, str] = {}
    for section in SECTIONS:
        merged.update(by_section[section])
    return merged


def _truthy(value: str) -> bool:
    return value.strip().lower() in {"1", "true", "yes", "on"}


def uv_arguments(settings: Mapping[str, str]) -> tuple[list[str], dict[str, str]]:
    """uv pip install arguments and environment variables equivalent to pip's install settings."""
    args: list[str] = []
    env: dict[str, str] = {}
    for key, value in sorted(settings.items()):
        if key in IGNORED:
            continue
        if key in LISTS:
            for item in value.split():
                args += [LISTS[key], item]
        elif key in SINGLE:
            args += [SINGLE[key], value.strip()]
        elif key in FLAGS:
            if _truthy(value):
                args.append(FLAGS[key])
        elif key == "cert":
            env["SSL_CERT_FILE"] = value.strip()
        else:
            raise UntranslatableSetting(f"pip setting {key!r} = {value!r} has no uv equivalent here")
    # pip takes the best version found on any of its sources (a local +cpu torch beside the registry's); uv's
    # default would stop at the first source that has the package
    args += ["--index-strategy", "unsafe-best-match"]
    return args, env


def pip_settings(pip_python: Path) -> dict[str, str]:
    """The install settings of that Python's pip (its config files and the PIP_* variables)."""
    listing = subprocess.run(
        [str(pip_python), "-m", "pip", "config", "list"], check=True, capture_output=True, text=True
    ).stdout
    return parse_pip_config(listing)


def install(venv: Path, requirements: Sequence[str], pip_python: Path | None = None, quiet: bool = True) -> int:
    """Run uv pip install into the venv, with the sources of pip_python's pip (default: the venv's);
    uv's exit status, or UNTRANSLATABLE."""
    python = venv / "bin" / "python"
    uv = venv / "bin" / "uv"
    try:
        args, env = uv_arguments(pip_settings(pip_python or python))
    except subprocess.CalledProcessError as error:
        print(f"uv_install: `pip config list` failed ({error.returncode}); installing with pip instead", file=sys.stderr)
        return UNTRANSLATABLE
    except UntranslatableSetting as error:
        print(f"uv_install: {error}; installing with pip instead", file=sys.stderr)
        return UNTRANSLATABLE
    command = [str(uv), "pip", "install", "--python", str(python), *(["--quiet"] if quiet else []), *args]
    code = subprocess.run([*command, *requirements], env={**os.environ, **env}).returncode
    print("uv_install: installed with uv" if code == 0 else f"uv_install: uv failed ({code})", file=sys.stderr)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--venv", type=Path, required=True, help="the venv to install into (uv installed in it)")
    parser.add_argument("--pip-python", type=Path, help="the Python whose pip's settings to translate (a venv made "
                        "without pip has none of its own; the config files and PIP_* variables are the same)")
    parser.add_argument("--verbose", action="store_true", help="uv's own progress output")
    parser.add_argument("requirements", nargs="+", help="what to install, as for pip install (after --)")
    options = parser.parse_args(argv)
    return install(options.venv, options.requirements, options.pip_python, quiet=not options.verbose)


if __name__ == "__main__":
    sys.exit(main())
