# Quick start: `make run` (demo corpus end to end) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)
SLURM_STAMP := $(VENV)/.slurm-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)
CORES ?= 2
export PATH := $(abspath $(BIN)):$(PATH)

.PHONY: run test test-slurm bench fuzz lint clean setup

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	$(BIN)/python -c "from lsfcorpus.synthesis.jit import ensure_disk_cache; ensure_disk_cache()"
	rm -f $(VENV)/.installed-*
	touch $@

run: $(STAMP)
	$(BIN)/lsfcorpus demo --config config.yaml
	$(BIN)/snakemake --cores $(CORES) --printshellcmds --rerun-triggers mtime
	@echo "corpus: results/corpus/frames/   report: reports/evaluation.html"

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q -n $(CORES) --dist loadscope

# The cluster path on a real scheduler: installs the executor plugin (the 'slurm' extra) and, as
# root with apt-get, Debian's slurm-wlm and munge; starts a single-node SLURM without accounting
# in a temp folder; builds a small study through profiles/slurm and locally; compares the corpus
# versions; stops the daemons (20 min measured on 2 cores shared with other builds, load ~15).
$(SLURM_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[slurm]'
	rm -f $(VENV)/.slurm-*
	touch $@

test-slurm: $(SLURM_STAMP)
	LSF_TEST_SLURM=1 $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_slurm.py

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_solve.py
	$(BIN)/python benchmarks/bench_hmm.py
	$(BIN)/python benchmarks/bench_headframe.py
	$(BIN)/python benchmarks/bench_workflow.py

# 5,000 mutated user files through every reader, each in a child process under a 4 GiB
# address-space limit and 20 s; prints the outcome table (tests/fuzz/fuzzkit.py).
fuzz: $(STAMP)
	$(BIN)/python tests/fuzz/run_fuzz.py --cases $(or $(FUZZ_CASES),5000) --jobs $(CORES)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/snakemake --lint

clean:
	rm -rf results reports logs .snakemake
