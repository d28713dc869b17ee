# Two commands do all the set-up on a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench clean browser screenshots

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $@

demo: setup
	$(BIN)/feudalnav demo

# compileall first: where PYTHONDONTWRITEBYTECODE is set (CI's images set it), every process a test starts would
# otherwise compile the project's modules again
test: setup browser
	$(BIN)/lint-imports
	$(BIN)/python -m compileall -q services sim_worker agent_worker api migrations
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
