# Two entry points for people (README quick start): `make demo` and `make test`.
# Everything is installed into .venv from the project's own files: pyproject.toml says what the
# package needs (ranges, for users who pip-install it), requirements.lock pins the whole
# environment `make` builds, so that a clean clone gets what passed CI. `make lock` renews it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock
PIP_VERSION := 26.3.1
UV_VERSION := 0.13.15

.PHONY: demo test bench lock clean

$(STAMP): pyproject.toml $(LOCK)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q 'pip==$(PIP_VERSION)'
	$(BIN)/pip install -q -c $(LOCK) -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sonojoint demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m bench

# Re-resolve every dependency at its newest allowed version, for every Python >= 3.11
# (--universal), into requirements.lock. Then `make test`, and commit the lock if it passes.
lock:
	$(PY) -m venv $(VENV)-lock
	$(VENV)-lock/bin/pip install -q 'uv==$(UV_VERSION)'
	$(VENV)-lock/bin/uv pip compile pyproject.toml --extra dev --universal \
	  --python-version 3.11 --quiet -o $(LOCK)
	rm -rf $(VENV)-lock

clean:
	rm -rf $(VENV) $(VENV)-lock .pytest_cache .mypy_cache .ruff_cache
