# The README's two commands: `make demo` (the main job: a short laptop training run with
# mtd.launch on an embedded Ray) and `make test` (the whole suite).
# Both create the virtual environment in .venv when it is missing, pyproject.toml changed or
# TORCH_SPEC changed. torch is installed first from TORCH_SPEC (the CPU wheel on our
# machines, PyPI's CUDA wheel on a Linux machine with network). pip keeps an installed torch
# that satisfies a new spec (a CPU build for `torch==2.13.0`): `make clean-venv` first to
# change the build.

PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
DEMO_STEPS ?= 12000
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TORCH_STAMP := $(VENV)/.torch-spec

.PHONY: demo random-demo test gpu-wheels peer-site peer-bench clean-venv FORCE

# Rewritten only when TORCH_SPEC differs from the last install's, so a new spec reinstalls
# (the stamp alone followed pyproject.toml, and an existing venv kept its torch).
$(TORCH_STAMP): FORCE
	@mkdir -p $(VENV); test "$$(cat $@ 2>/dev/null)" = "$(TORCH_SPEC)" || echo "$(TORCH_SPEC)" > $@

$(STAMP): pyproject.toml $(TORCH_STAMP)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m mtd.launch --strategy cpa --config laptop --steps $(DEMO_STEPS)

random-demo: $(STAMP)
	$(PY) -m mtd.demo

test: $(STAMP)
	$(PY) -m pytest -q

# Wheels of the packages a GPU machine with PyTorch but no network lacks (the lent device
# machines: Python 3.12, see cluster/gpu-check.sh), at the versions of this venv; all are
# pure Python, ~1 MB together.
# what the GPU machines' image lacks (crafter's imageio and pillow are there: device KINDS.md)
GPU_WHEELS := gymnasium farama-notifications crafter opensimplex ruamel.yaml
gpu-wheels: $(STAMP)
	rm -rf .whl && mkdir -p .whl
	$(PY) -m pip wheel --quiet --no-deps -w .whl $$($(PY) -m pip freeze | \
	    grep -iE '^($(subst $() ,|,$(subst .,\.,$(GPU_WHEELS))))==')
	ls .whl

# The peer of issue 4's speed target, for `python -m mtd.bench peer` only (not a dependency of
# the project): sheeprl 0.8.4 and the packages it imports that .venv lacks, pinned, into .peer/
# with --no-deps, so that .venv (its CPU torch, numpy, gymnasium) stays as it is (~210 MB).
PEER_PACKAGES := sheeprl==0.8.4 hydra-core==1.3.8 omegaconf==2.3.1 antlr4-python3-runtime==4.9.3 \
    lightning==2.6.6 pytorch-lightning==2.6.6 lightning-utilities==0.15.3 torchmetrics==1.9.0 \
    opencv-python-headless==5.1.0.95 python-dotenv==1.2.4 rich==15.0.0 markdown-it-py==4.3.0 \
    mdurl==0.1.2
peer-site: $(STAMP)
	rm -rf .peer
	$(PY) -m pip install --quiet --no-deps --target .peer $(PEER_PACKAGES)

PEER_ARGS ?= --config paper --repeats 5
peer-bench: $(STAMP)
	test -d .peer || $(MAKE) peer-site
	PYTHONPATH=.peer $(PY) -m mtd.bench peer $(PEER_ARGS)

clean-venv:
	rm -rf $(VENV)
