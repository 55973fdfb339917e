# make setup: create .venv (if missing) and install the project with its test extras; quick when
# nothing changed. make test: run the test suite. make eval: the main job, the default config on
# procedural houses (100 episodes). make bench: the kernel and simulator benchmarks.
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp

.PHONY: setup test eval bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, the CPU wheel on local disk: a plain requirement could pull a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,embedding]'
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q

eval: setup
	$(VENV)/bin/mvpnav eval --out runs/make-eval --resume

bench: setup
	$(VENV)/bin/mvpnav bench kernels
	$(VENV)/bin/mvpnav bench sim

clean:
	rm -rf $(VENV) build *.egg-info
