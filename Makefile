# The two commands the README documents: `make course` and `make test`.
SHELL := /bin/bash
PYTHON := .venv/bin/python
# No model hub is needed anywhere in the course; set HF_HUB_OFFLINE=0 to use one.
export HF_HUB_OFFLINE ?= 1
export MUJOCO_GL ?= egl

.PHONY: setup course test clean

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

clean:
	rm -rf build workspace
