# The two commands the README documents: `make course` and `make test`.
SHELL := /bin/bash
PYTHON := .venv/bin/python
# No model hub is needed anywhere in the course; set HF_HUB_OFFLINE=0 to use one.
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl

.PHONY: setup course test workshop-kit workshop-kit-install clean

setup:
	bash scripts/setup_env.sh

# Execute every notebook top to bottom at workshop scale (override with COURSE_SCALE=full, or
# run a few with NOTEBOOKS="notebooks/00_setup.ipynb"). The runner prints each cell as it starts and
# ends, with times, and a time table at the end; executed copies (and timings.json) land in
# build/notebooks, HTML pages to read without Jupyter in build/notebooks/html (open index.html;
# --no-html skips them), the committed notebooks stay clean.
NOTEBOOKS ?= notebooks/*.ipynb
course: setup
	COURSE_SCALE=$${COURSE_SCALE:-workshop} $(PYTHON) -m course_lib.run_course --output-dir build/notebooks $(NOTEBOOKS)

# Library tests, then every notebook at smoke scale. Two torch threads: on a 2-core machine
# more threads contend and slow training steps many times over.
test: setup
	COURSE_SCALE=smoke OMP_NUM_THREADS=2 $(PYTHON) -m pytest --nbmake --nbmake-timeout=600 tests notebooks

# A workshop kit: every artefact the notebooks reuse (recorded datasets, trained ACT policies, fine-tuned
# VLAs), built once at COURSE_SCALE (default workshop; what workspace/ holds already is reused) and packed
# with a manifest of sha256s into one .tar. On each student laptop, workshop-kit-install checks it and
# unpacks it into workspace/ (FORCE=1 replaces artefacts there that differ from the kit's).
KIT_SCALE = $(or $(COURSE_SCALE),workshop)
KIT_OUTPUT ?= build/so100-workshop-kit-$(KIT_SCALE).tar
workshop-kit: setup
	$(PYTHON) -m course_lib.kit build --scale $(KIT_SCALE) --output $(KIT_OUTPUT)

ifneq ($(filter workshop-kit-install,$(MAKECMDGOALS)),)
ifndef KIT
$(error usage: make workshop-kit-install KIT=path/to/kit.tar [FORCE=1])
endif
endif
workshop-kit-install: setup
	$(PYTHON) -m course_lib.kit install "$(KIT)" --scale $(KIT_SCALE) $(if $(FORCE),--force)

clean:
	rm -rf build workspace
