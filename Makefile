VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PIPELINE_OUT ?= runs/pipeline
SUITE_OUT ?= runs/suite
SUITE_ZOOM_OUT ?= runs/suite-rvt-zoom
LEROBOT_VENV ?= .venv-lerobot
LEROBOT_CHECK_OUT ?= runs/lerobot-check
# tcmalloc speeds CPU training (with glibc malloc the 3D convs spend long in page faults):
# preloaded when the library is on the machine (Debian: libtcmalloc-minimal4).
WITH_TCMALLOC := tc=$$(ls /usr/lib/*-linux-gnu/libtcmalloc_minimal.so.4 2>/dev/null | head -n1); \
	if [ -n "$$tc" ]; then export LD_PRELOAD=$$tc; fi;

.PHONY: install test pipeline reproduce reproduce-rvt reproduce-rvt-zoom bench gpu-check lerobot-check clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip >/dev/null
	# The CPU torch wheel first: an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install torch==2.13.0
	echo "torch==2.13.0" > $(VENV)/constraints.txt
	$(PY) -m pip install -c $(VENV)/constraints.txt -e '.[dev,tensorboard,lerobot,ray]'
	# LeRobot's dataset class without its dependency pins (huggingface-hub<0.36 would downgrade
	# transformers); its runtime dependencies come with the [lerobot] extra above.
	$(PY) -m pip install -c $(VENV)/constraints.txt --no-deps lerobot-dataset==0.4.4
	# Best effort: tcmalloc from Debian when we may install system packages.
	-if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && ! ls /usr/lib/*-linux-gnu/libtcmalloc_minimal.so.4 >/dev/null 2>&1; then \
		(apt-get install -y -q libtcmalloc-minimal4 >/dev/null 2>&1 || \
		 (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q libtcmalloc-minimal4 >/dev/null 2>&1)) || \
		echo "note: libtcmalloc-minimal4 not installed; training will be slower"; fi
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(WITH_TCMALLOC) $(PY) -m pytest -q

pipeline: $(STAMP)
	$(WITH_TCMALLOC) $(VENV)/bin/peract pipeline --recipe default --out $(PIPELINE_OUT)

# The paper's experiment: every registered task, one multi-task agent, Table 1's layout (about 2 h).
reproduce: $(STAMP)
	$(WITH_TCMALLOC) $(VENV)/bin/peract pipeline --recipe suite --out $(SUITE_OUT)

# The same experiment with RVT, PerAct's successor, on the same demos and keyframes (made here when
# `make reproduce` has not made them): SUITE_OUT/run-rvt, SUITE_OUT/results-rvt.md.
reproduce-rvt: $(STAMP)
	$(WITH_TCMALLOC) $(VENV)/bin/peract pipeline --recipe suite_rvt --out $(SUITE_OUT)

# The successor with RVT-2's coarse-to-fine zoom, in its own
# folder (its run-rvt/ would clash with reproduce-rvt's): SUITE_ZOOM_OUT/results-rvt.md.
reproduce-rvt-zoom: $(STAMP)
	$(WITH_TCMALLOC) $(VENV)/bin/peract pipeline --recipe suite_rvt_zoom --out $(SUITE_ZOOM_OUT)

bench: $(STAMP)
	$(WITH_TCMALLOC) $(PY) bench/generate.py
	$(WITH_TCMALLOC) $(PY) bench/voxelize.py
	$(WITH_TCMALLOC) $(PY) bench/train_step.py
	$(WITH_TCMALLOC) $(PY) bench/translation_head.py
	$(WITH_TCMALLOC) $(PY) bench/decoder.py
	$(WITH_TCMALLOC) $(PY) bench/loader.py
	$(WITH_TCMALLOC) $(PY) bench/view.py

# The GPU check of docs/experiments.md (about 8 minutes on one GPU; fails at once without CUDA).
gpu-check: $(STAMP)
	VENV=$(VENV) bash bench/gpu_check.sh

# LeRobot in an environment of its own: `lerobot` 0.4.4 with its torch pin (< 2.11) and torchvision
# loads our export with LeRobotDataset and trains a small ACT a few steps with lerobot-train.
# PyPI has no CPU wheel of torch < 2.11 for x86_64: this installs its CUDA build (about 8 GB in the
# venv, a few minutes), which runs on the CPU; on aarch64 the same pins are CPU wheels (about 0.7 GB).
$(LEROBOT_VENV)/.installed:
	test -x $(LEROBOT_VENV)/bin/python || python3 -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/python -m pip install --upgrade pip >/dev/null
	$(LEROBOT_VENV)/bin/python -m pip install torch==2.9.1 torchvision==0.24.1 lerobot==0.4.4
	touch $@

lerobot-check: $(STAMP) $(LEROBOT_VENV)/.installed
	rm -rf $(LEROBOT_CHECK_OUT)
	$(WITH_TCMALLOC) $(PY) -m peract_cli.main generate --recipe smoke --out $(LEROBOT_CHECK_OUT)/demos --no-progress
	$(PY) -m peract_cli.main export $(LEROBOT_CHECK_OUT)/demos --video --out $(LEROBOT_CHECK_OUT)/lerobot --no-progress
	$(LEROBOT_VENV)/bin/python tools/lerobot_check.py $(LEROBOT_CHECK_OUT)/lerobot

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) runs
