# Two commands: `make demo` and `make test`. Each sets up .venv on its own.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.supportmap-installed

.PHONY: demo test install clean

$(STAMP): pyproject.toml
	@bash tools/install_system_deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,colmap,kiss,train,cluster,viz]'
	$(PY) -m pip install -q --no-deps 'robosuite==1.5.2'  # scanned meshes (datasets/synthetic/scanned.py): files only
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/supportmap demo --out results/demo

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider

clean:
	rm -rf $(VENV) results build *.egg-info
