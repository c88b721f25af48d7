# Two commands: `make run` (full grasp, headless) and `make test` (the whole suite).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test lint bench clean

# Mesa's EGL for PyBullet's EGL renderer (the sim's default camera backend).
SYSTEM_PACKAGES := libegl1 libgl1-mesa-dri libegl-mesa0

$(STAMP): pyproject.toml
	dpkg -s $(SYSTEM_PACKAGES) >/dev/null 2>&1 || \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(SYSTEM_PACKAGES))
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(PY) launch.py

# The whole suite on two pytest-xdist workers (the process episodes first: tests/conftest.py).
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -n 2 --dist load

lint: $(STAMP)
	$(PY) -m ruff check .

# The benchmarks of docs/benchmarks.md (about 75 minutes on 2 cores; not part of CI).
bench: $(STAMP)
	$(PY) -m bench.transport --json bench/results/transport.json
	$(PY) -m bench.transport --acl --json bench/results/transport_acl.json
	$(PY) -m bench.sim --json bench/results/sim_lockstep.json
	$(PY) -m bench.sim_render --n 30 --json bench/results/sim_render.json
	$(PY) -m bench.vision --n 60 --seed 0 --json bench/results/vision_egl.json
	$(PY) -m bench.perception --n 124 --seed 0 --json bench/results/perception.json
	$(PY) -m bench.estimator --n 10 --seed 0 --json bench/results/estimator.json
	$(PY) -m bench.controller --json bench/results/controller.json
	$(PY) -m bench.online_update --n 200 --seed 0 --json bench/results/online_update.json
	$(PY) -m bench.ik --n 10000 --seed 1 --json bench/results/ik.json
	$(PY) -m bench.offline_planning --n 200 --seed 0 --q0 a --json bench/results/offline_planning_a_n200.json
	$(PY) -m bench.e2e --n 20 --seed 0 --q0 a --json bench/results/e2e_a.json
	$(PY) -m bench.e2e --n 20 --seed 0 --q0 b --json bench/results/e2e_b.json
	$(PY) -m bench.faults --seed 0 --json bench/results/faults.json

clean:
	rm -rf $(VENV) build *.egg-info
