# kfalign: `make test` and `make demo` work on a clean clone (they create .venv
# and build the Rust extension); reruns reuse .venv and target/.
SHELL := /bin/bash
export PATH := $(HOME)/.cargo/bin:$(PATH)
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
DEPS := $(VENV)/.deps-stamp
EXT := $(VENV)/.ext-stamp
RUST_SRC := $(wildcard src/*.rs) Cargo.toml pyproject.toml

.PHONY: test demo bench build rust-test py-test clean

$(VPY):
	$(PYTHON) -m venv $(VENV)

$(DEPS): $(VPY) pyproject.toml
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q "maturin>=1.9.4,<2" numpy pyarrow PyYAML tqdm matplotlib pytest pykalman scipy
	touch $(DEPS)

# maturin develop reuses target/ (a no-op rebuild takes seconds).
$(EXT): $(DEPS) $(RUST_SRC)
	$(VENV)/bin/maturin develop --release -q
	touch $(EXT)

build: $(EXT)

rust-test:
	cargo test --profile rtest -q

py-test: build
	$(VPY) -m pytest -q

test: build rust-test py-test

demo: build
	@rm -rf demo-out
	$(VENV)/bin/kfalign simulate --detector velo --tracks 20000 --seed 1 --out demo-out/velo
	$(VENV)/bin/kfalign fit --geometry demo-out/velo/geometry.yaml --hits demo-out/velo/hits.parquet --out demo-out/velo/fit

bench: build
	$(VPY) benchmarks/bench_fit.py

clean:
	rm -rf $(VENV) target demo-out
