# gmbcd_jax: `make experiment NAME=drift_leg` installs on first use and runs a study; `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
NAME ?= drift_leg
# Optional study arguments: SEEDS=n or A:B (seeds A..B-1, beside those in OUT) ALGOS=a,b STEPS=n PRESET=thesis|quick|tiny OUT=dir FORCE=1
ARGS := $(if $(SEEDS),--seeds $(SEEDS)) $(if $(ALGOS),--algos $(ALGOS)) $(if $(STEPS),--steps $(STEPS)) \
        $(if $(PRESET),--preset $(PRESET)) $(if $(OUT),--out $(OUT)) $(if $(FORCE),--force)

.PHONY: install test experiment results claims bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# The end-to-end trainer tests (the largest programs) and the sharding test run in a second process
# beside the rest, one per core (17-20 minutes each on a 2-core CPU); its log follows the
# first's, and either failing fails the target.
SECOND := tests/test_trainer.py tests/test_sharding.py
test: $(STAMP)
	@JAX_PLATFORMS=cpu JAX_ENABLE_COMPILATION_CACHE=false $(PY) -m pytest --durations=12 $(SECOND) > .pytest_trainer.log 2>&1 & trainer=$$!; \
	JAX_PLATFORMS=cpu $(PY) -m pytest --durations=12 tests $(addprefix --ignore=,$(SECOND)); rest=$$?; \
	wait $$trainer; trained=$$?; cat .pytest_trainer.log; exit $$(( rest || trained ))

experiment: $(STAMP)
	$(PY) -m gmbcd_jax experiment $(NAME) $(ARGS)

results: $(STAMP)
	$(PY) -m gmbcd_jax results $(NAME) $(if $(OUT),--out $(OUT))

# The job plan's status (experiments/jobs.tsv) and docs/RESULTS.md's claims table, from docs/results/.
claims: $(STAMP)
	$(PY) -m gmbcd_jax jobs --write
	$(PY) -m gmbcd_jax claims

bench: $(STAMP)
	$(PY) -m benchmarks.run $(if $(PRESET),--preset $(PRESET))

clean:
	rm -rf $(VENV) .pytest_cache .pytest_trainer.log
