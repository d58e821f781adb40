# cageverify: two commands set everything up on a fresh machine.
#   make prove   venv + install + `cageverify prove` on the paper's cages
#   make test    venv + install + lint + type check + the whole test suite
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: prove test lint typecheck pytest property fast mutation-fast bench ledger plot clean models

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	@touch $(STAMP)

prove: $(STAMP)
	$(BIN)/cageverify prove; rc=$$?; [ $$rc -le 1 ] || exit $$rc  # exit 1 = a finding, shown above

lint: $(STAMP)
	$(BIN)/ruff check cageverify tests property_tests bench

typecheck: $(STAMP)
	$(BIN)/mypy cageverify

pytest: $(STAMP)
	$(BIN)/python -m pytest

test: lint typecheck pytest mutation-fast

property: $(STAMP)
	$(BIN)/python -m pytest property_tests

mutation-fast: $(STAMP)
	$(BIN)/python bench/mutation.py --fast

bench: $(STAMP)
	$(BIN)/python bench/bench_prove.py
	$(BIN)/python bench/bench_arbitration.py
	$(BIN)/python bench/bench_env.py
	$(BIN)/python bench/bench_audit.py

ledger: $(STAMP)
	$(BIN)/cageverify prove --ledger proofs/kuutti2021 > /dev/null; rc=$$?; [ $$rc -le 1 ] || exit $$rc

plot: $(STAMP)
	$(BIN)/cageverify plot -o proofs/kuutti2021/cages.png

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis build *.egg-info

# the shipped models: five configs x three seeds, two at a time (about 6 min each on one core)
MODELS := ddpg ddpg_sc ddpg_sc_nopenalty shallow_ddpg shallow_ddpg_sc
models: $(STAMP)
	printf '%s\n' $(foreach m,$(MODELS),$(foreach s,0 1 2,$(m):$(s))) | \
	  xargs -P 2 -I{} sh -c 'm=$${1%%:*}; s=$${1##*:}; $(BIN)/cageverify train training/$$m.toml --seed $$s -o training/runs/$$m/seed$$s --json > /dev/null' _ {}
