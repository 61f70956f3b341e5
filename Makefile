# hdrsff — the two commands a newcomer needs: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo demo-acquire test bench validate clean setup bytecode

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test,acquire,napari,dask]"
	touch $(STAMP)

# the package's bytecode, as `pip install` writes it for an installed package (an editable checkout
# otherwise compiles every module at every start where PYTHONDONTWRITEBYTECODE is set)
bytecode: $(STAMP)
	$(PY) -m compileall -q src >/dev/null

demo: bytecode
	$(PY) -m hdrsff.demo --out demo-out

# a capture through Micro-Manager on the simulated microscope (the screw), reconstructed as it captures
demo-acquire: bytecode
	rm -rf demo-acquire
	$(PY) -m hdrsff acquire --config simulated:screw --z -0.8:360.3:27.78 --exposures 0.625,2.5,10,40,160 \
		--out demo-acquire --reconstruct

test: bytecode
	$(PY) -m pytest -q -n 2 tests

# the speed figures of docs/performance.md (about 8 minutes on 2 cores): defaults, --stream, --fast and the
# OpenCV peer alternated on the 70-frame and the 2 MP x 30 stacks, then --follow at 20 frames/s
bench: bytecode
	$(PY) benchmarks/bench_hdr.py --big
	$(PY) benchmarks/bench_follow.py
	$(PY) benchmarks/bench_follow.py --fast
	$(PY) benchmarks/bench_focus.py
	$(PY) benchmarks/bench_floor.py

# the validation table on every data set with truth (docs/validation.md; 6-11 minutes on 2 cores)
validate: bytecode
	$(PY) -m hdrsff experiment validate --out validation-out --docs docs/validation.md --quiet
	@cat docs/validation.md

clean:
	rm -rf $(VENV) demo-out demo-acquire validation-out .pytest_cache
