# Two commands do all the set-up on a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench clean browser screenshots

setup: $(VENV)/.installed

# pip byte-compiles every file it installs, one at a time: over half of the set-up's time. The packages are installed
# without that and compiled here on every core, less what no process of the project or its tests imports (the test
# suites of the packages, torch's optional sympy / networkx, pybullet's examples, and the subpackages no process of a
# test run imported when the processes listed their site-packages modules at exit on 2026-12-25: ONNX's reference
# evaluator, ONNX Runtime's model tools, graphql, torch's inductor code generators, elastic and checkpoint
# packages, ...); a file that does not compile (one of torch's test helpers is Python 3.12 syntax) is left as pip
# leaves it. A module left out is compiled where it is imported, as without this step
NOT_IMPORTED := /(tests?|sympy|mpmath|networkx|pybullet_envs|pybullet_examples|pybullet_data|pybullet_utils|pybullet_robots|testing/_internal)/|site-packages/(onnx/reference|onnxruntime/(transformers|tools|quantization)|graphql|hypothesis_graphql|numpy/distutils|markdown_it|fsspec|functorch|torch/distributed/(elastic|checkpoint)|torch/_export/db|torch/_inductor/(codegen|fx_passes|kernel)|schemathesis/cli|hypothesis/extra|(sqlalchemy|alembic)/testing)/

# uv installs the packages in about two thirds of pip's time (bench/bench_setup.py); tools/uv_install.py gives uv the
# sources pip is configured with, and uv puts pip into the venv too. Where uv cannot be installed or used, the venv's
# own pip installs, as before; INSTALLER=pip forces that
INSTALLER ?= uv
UV := uv==0.13.15

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv --without-pip $(VENV)
	{ test "$(INSTALLER)" = uv && \
		$(PYTHON) -m pip install --quiet --disable-pip-version-check --root-user-action=ignore --prefix $(VENV) '$(UV)' && \
		$(BIN)/python tools/uv_install.py --venv $(VENV) --pip-python $(PYTHON) -- pip -e '.[dev]'; } || \
	{ $(BIN)/python -m ensurepip --default-pip >/dev/null && $(BIN)/pip install --quiet --upgrade pip && \
		$(BIN)/pip install --quiet --no-compile -e '.[dev]'; }
	$(BIN)/python -m compileall -q -j 0 -x '$(NOT_IMPORTED)' "$$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
		|| echo "(files above that did not compile, as with pip, are compiled where imported)"
	touch $@

demo: setup
	$(BIN)/feudalnav demo

# compileall first: where PYTHONDONTWRITEBYTECODE is set (CI's images set it), every process a test starts would
# otherwise compile the project's modules again (and every xdist worker the test files it collects); for the same
# reason pytest's assertion rewrite of the test modules is cached once, not by each worker (tools/rewrite_tests.py)
test: setup browser
	$(BIN)/lint-imports
	$(BIN)/python -m compileall -q services sim_worker agent_worker api migrations tests bench
	$(BIN)/python tools/rewrite_tests.py tests
	$(BIN)/pytest -q -n auto --dist loadfile --no-loadscope-reorder

# the browser tests drive Debian's chromium (Playwright's own browser download is not used); installed when absent
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
		{ apt-get install -y chromium || { apt-get update && apt-get install -y chromium; }; } || \
		echo "chromium could not be installed: the browser tests will skip"

# the dashboard screenshots of the README, made by the browser tests
screenshots: setup browser
	FEUDALNAV_SCREENSHOTS=docs/screenshots $(BIN)/pytest -q tests/test_dashboard_browser.py

bench: setup
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info
