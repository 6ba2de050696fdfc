# kfalign: `make test` and `make demo` work on a clean clone (they create .venv
# and build the Rust extension); reruns reuse .venv and target/.
SHELL := /bin/bash
export PATH := $(HOME)/.cargo/bin:$(PATH)
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
DEPS := $(VENV)/.deps-stamp
EXT := $(VENV)/.ext-stamp
RUST_SRC := $(shell find src -name '*.rs') Cargo.toml pyproject.toml

.PHONY: test demo demo-ops bench bench-large build rust-test py-test fuzz clean

$(VPY):
	$(PYTHON) -m venv $(VENV)

$(DEPS): $(VPY) pyproject.toml
	@echo "make: installing the Python dependencies into $(VENV) (pip; a minute or two the first time)"
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q "maturin>=1.9.4,<2" numpy pyarrow PyYAML "pydantic>=2,<3" tqdm matplotlib pytest "hypothesis>=6.80" pykalman scipy \
		dask distributed uproot awkward "SQLAlchemy>=2,<3" "psycopg[binary]>=3.1"
	touch $(DEPS)

# maturin develop reuses target/ (a no-op rebuild takes seconds).
$(EXT): $(DEPS) $(RUST_SRC)
	@echo "make: building the Rust extension kfalign._core (maturin develop --release): about 7 minutes on 2 cores"
	@echo "      the first time, seconds when target/ is up to date; cargo's progress follows"
	$(VENV)/bin/maturin develop --release
	touch $(EXT)

build: $(EXT)

rust-test:
	@echo "make: building and running the Rust tests (cargo test, profile rtest): the first build takes about"
	@echo "      7 minutes on 2 cores, reruns seconds"
	cargo test --profile rtest -q

py-test: build
	$(VPY) -m pytest -q

test: build rust-test py-test

# Fuzzing, the long run: the property-based tests of tests/test_fuzz.py (readers, config, API,
# CLI) with 2000 examples per target (make test runs them with 25, in seconds).
# FUZZ_EXAMPLES=N sets the count.
fuzz: build
	@echo "make: the core's entry points on hostile numbers (proptest, src/props.rs): $${PROPTEST_CASES:-200000} cases"
	PROPTEST_CASES=$${PROPTEST_CASES:-200000} cargo test --profile rtest -q props
	KFALIGN_FUZZ=long $(if $(FUZZ_EXAMPLES),KFALIGN_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES)) \
		$(VPY) -m pytest -q tests/test_fuzz.py --hypothesis-show-statistics

# The VELO alignment demo: simulate, misalign, align without and with vertices, report.
# DEMO_ARGS passes options on, e.g. make demo DEMO_ARGS="--tracks 20000" (python -m kfalign.demo --help).
demo: build
	$(VPY) -m kfalign.demo --out demo-out $(DEMO_ARGS)

# Alignment as an operation: 20 runs of a drifting VELO half aligned into a conditions store.
demo-ops: build
	$(VPY) -m kfalign.demo_operation --out ops-out

# Figures, not tests (benchmarks/README.md). bench_acts needs `.venv/bin/pip install
# pyacts` and says so otherwise; the 20 000-module tracker takes minutes: bench-large.
bench: build
	$(VPY) benchmarks/bench_fit.py
	$(VPY) benchmarks/bench_align.py
	$(VPY) benchmarks/bench_acts.py
	$(VPY) benchmarks/bench_scaling.py

bench-large: build
	$(VPY) benchmarks/bench_large.py

clean:
	rm -rf $(VENV) target demo-out ops-out
