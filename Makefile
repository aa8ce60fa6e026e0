VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# tcmalloc roughly halves train-step time on CPU (page faults dominate with glibc malloc); used when present.
TCMALLOC := $(firstword $(wildcard /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4 /usr/lib/aarch64-linux-gnu/libtcmalloc_minimal.so.4))
RUN_ENV := $(if $(TCMALLOC),LD_PRELOAD=$(TCMALLOC),)
PIPELINE_OUT ?= runs/pipeline

.PHONY: install test pipeline bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip >/dev/null
	# The CPU torch wheel first: an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install torch==2.13.0
	echo "torch==2.13.0" > $(VENV)/constraints.txt
	$(PY) -m pip install -c $(VENV)/constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(RUN_ENV) $(PY) -m pytest -q

pipeline: $(STAMP)
	$(RUN_ENV) $(VENV)/bin/peract pipeline --preset default --out $(PIPELINE_OUT)

bench: $(STAMP)
	$(RUN_ENV) $(PY) bench/generate.py

clean:
	rm -rf $(VENV) runs
