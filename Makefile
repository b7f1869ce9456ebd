# Two commands do all setup on a fresh machine: `make demo` and `make test`.
# The venv's interpreter: CPython 3.12 where the machine has one (on the PATH, or installed by
# pyenv beside its default python3), else python3 (perloc runs on 3.11 and later). On 3.12
# coverage.py measures through sys.monitoring: 5.5 CPU-s added to the parsers' fuzz tests
# against 41 by 3.11's trace function, 3 of the suite's 16.9 minutes there
# (docs/reliability.md); the pinned results are the same on both.
PYTHON312 := $(firstword $(foreach p,python3.12 $(wildcard $(HOME)/.pyenv/versions/3.12*/bin/python3.12),\
    $(shell $(p) -c "" > /dev/null 2>&1 && echo $(p))))
PYTHON ?= $(or $(PYTHON312),python3)
VENV := .venv
BIN := $(VENV)/bin
DEMO_DIR ?= demo_output

# `make bench` runs every benchmarks/bench_*.py; `make bench NAME=learn` only bench_learn.py.
BENCHES := $(sort $(wildcard benchmarks/bench_*.py))
ifdef NAME
ifneq ($(filter bench,$(MAKECMDGOALS)),)
ifeq ($(wildcard benchmarks/bench_$(NAME).py),)
$(error no benchmark benchmarks/bench_$(NAME).py; NAME is one of: $(patsubst benchmarks/bench_%.py,%,$(BENCHES)))
endif
endif
BENCHES := benchmarks/bench_$(NAME).py
endif

.PHONY: demo test browser lint bench fuzz clean constraints numbers

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(VENV)/.installed: $(BIN)/activate pyproject.toml constraints.txt
	$(BIN)/pip install --quiet -c constraints.txt -e .
	touch $@

$(VENV)/.installed-test: $(BIN)/activate pyproject.toml constraints.txt
	$(BIN)/pip install --quiet -c constraints.txt -e ".[test,bench]"
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/perloc demo -o $(DEMO_DIR)

# the HTML report is tested in a real browser: Debian's headless Chromium
browser:
	@command -v chromium > /dev/null || { \
	    SUDO=""; \
	    [ "$$(id -u)" = 0 ] || SUDO="sudo"; \
	    echo "installing Debian's chromium (apt-get) for the HTML report tests"; \
	    $$SUDO apt-get install -y -q chromium > /dev/null 2>&1 || { \
	        $$SUDO apt-get update -q > /dev/null && \
	        $$SUDO apt-get install -y -q chromium > /dev/null; \
	    }; \
	}

# the suite on 2 processes (pytest-xdist; a module's tests stay on one, so that its shared
# fixtures are built once; the longest modules first, tests/conftest.py), with coverage.py's
# report of perloc per module (docs/reliability.md), measured through sys.monitoring on 3.12+
test: $(VENV)/.installed-test browser
	$(BIN)/ruff check .
	$(BIN)/python tools/numbers.py check
	COVERAGE_CORE=$$($(BIN)/python -c 'import sys; print("sysmon" if sys.version_info >= (3, 12) else "ctrace")') \
	    $(BIN)/python -m pytest -q -n 2 --dist loadscope --no-loadscope-reorder \
	    --cov=perloc --cov-report=term

# the fuzz tests (tests/*/test_fuzz.py) with FUZZ_EXAMPLES random examples each, instead of
# the few hundred fixed ones `make test` runs; a failure is saved in .hypothesis/ and replayed
FUZZ_EXAMPLES ?= 10000
fuzz: $(VENV)/.installed-test
	HYPOTHESIS_PROFILE=fuzz HYPOTHESIS_MAX_EXAMPLES=$(FUZZ_EXAMPLES) \
	    $(BIN)/python -m pytest -q -m fuzz --hypothesis-show-statistics --durations=0

# every results table against the code it depends on (tools/numbers.py; make test runs it)
numbers:
	python3 tools/numbers.py check

lint: $(VENV)/.installed-test
	$(BIN)/ruff check .

bench: $(VENV)/.installed-test
	@for f in $(BENCHES); do \
	    echo "=== $$f"; \
	    $(BIN)/python $$f || exit 1; \
	done

clean:
	rm -rf $(VENV) $(DEMO_DIR) build *.egg-info

# the versions of every dependency, as installed now, into constraints.txt (then re-measure)
constraints: $(VENV)/.installed-test
	{ sed -n '1,3p' constraints.txt; $(BIN)/pip freeze --exclude-editable | grep -v '^perloc'; } \
	    > constraints.txt.tmp && mv constraints.txt.tmp constraints.txt
