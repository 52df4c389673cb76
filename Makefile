# testudo: `make demo` runs the main job, `make test` the whole suite, `make check` its fast part
# (no process, no browser); each sets up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test check lint format setup clean bench

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The main job: what Theorem 1 says of the paper's example, then a live multi-process run with
# its dashboard (open the printed URL; 300 steps at 20 steps/s), then the analysis of its log,
# then the dashboard replays the run until Ctrl-C (not with CI=true or without a terminal).
demo: $(STAMP)
	$(BIN)/testudo check scenarios/paper-example-1.toml
	@out=runs/demo-$$(date +%Y%m%d-%H%M%S); \
	$(BIN)/testudo run scenarios/formation-wedge.toml --pace 20 --out $$out && \
	$(BIN)/testudo analyze $$out/run.mcap --plots $$out/figures --report $$out/report.html && \
	echo "demo: figures in $$out/figures, report $$out/report.html" && \
	$(BIN)/testudo replay $$out --after-run

test: $(STAMP)
	bash scripts/ensure-chromium.sh
	bash scripts/ensure-mcap-ts.sh
	bash scripts/ensure-foxglove-schemas.sh
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The fast subset: every test that starts no process, opens no Zenoh session and drives no
# browser (tests/conftest.py fails an unmarked test that does), and no long run.
check: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not zenoh and not browser and not slow and not process"

bench: $(STAMP)
	$(BIN)/testudo bench

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) runs .pytest_cache
