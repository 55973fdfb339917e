# make setup: create .venv (if missing) and install the project with its test extras; quick when
# nothing changed. make test: run the test suite. make bench: the kernel and simulator benchmarks.
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp

.PHONY: setup test bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, the CPU wheel on local disk: a plain requirement could pull a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q

bench: setup
	$(VENV)/bin/mvpnav bench kernels
	$(VENV)/bin/mvpnav bench sim

clean:
	rm -rf $(VENV) build *.egg-info
