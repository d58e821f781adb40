# cageverify: two commands set everything up on a fresh machine.
#   make prove   venv + install + `cageverify prove` on the paper's cages
#   make test    venv + install + lint + type check + the whole test suite
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: prove test test-fast lint typecheck pytest property mutation-fast bench ledger plot clean models evidence report check-traces

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[test]'
	@touch $(STAMP)

prove: $(STAMP)
	$(BIN)/cageverify prove; rc=$$?; [ $$rc -le 1 ] || exit $$rc  # exit 1 = a finding, shown above

lint: $(STAMP)
	$(BIN)/ruff check cageverify tests property_tests bench
	$(BIN)/lint-imports  # the layers of docs/architecture.md (pyproject.toml)

typecheck: $(STAMP)
	$(BIN)/mypy cageverify

# two workers (pytest-xdist), one module per worker at a time: the machines here have 2 cores
pytest: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadscope

test: lint typecheck pytest mutation-fast

# what is not marked slow: no system test (tests/system/), no long campaign or training run
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadscope -m "not slow"

property: $(STAMP)
	$(BIN)/python -m pytest property_tests

mutation-fast: $(STAMP)
	$(BIN)/python bench/mutation.py --fast

bench: $(STAMP)
	$(BIN)/python bench/bench_cli_startup.py
	$(BIN)/python bench/bench_prove.py
	$(BIN)/python bench/bench_arbitration.py
	$(BIN)/python bench/bench_env.py
	$(BIN)/python bench/bench_audit.py
	$(BIN)/python bench/bench_bmc.py
	$(BIN)/python bench/bench_reach.py
	$(BIN)/python bench/bench_invariant.py
	$(BIN)/python bench/bench_netbounds.py
	$(BIN)/python bench/bench_falsify.py
	$(BIN)/python bench/bench_determinism.py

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

# the safety case of the bundled system (reports/): every evidence record, then the PDF.
# Exit codes (README): 0 all good, 1 a finding, 2 bad input, 3 inconclusive or an internal error.
# A finding (1) is what a record is for and goes on; 2 and 3 stop make, except that envelope's
# 3 goes on too: its unknown cells are a documented outcome (ok3). Run it from a clean commit:
# every record then names that commit, and the case its date (reports/README.md).
EV   := reports/evidence
CAMP := campaigns
DDPG_SC := training/runs/ddpg_sc
ok  = rc=$$?; [ $$rc -le 1 ] || { echo "make: exit code $$rc is not 0 or 1" >&2; exit $$rc; }
ok3 = rc=$$?; [ $$rc -le 1 ] || [ $$rc -eq 3 ] || { echo "make: exit code $$rc is not 0, 1 or 3" >&2; exit $$rc; }
evidence: $(STAMP)
	$(BIN)/cageverify prove --ledger proofs/kuutti2021 --evidence $(EV) > /dev/null; $(ok)
	$(BIN)/cageverify check-ledger proofs/kuutti2021 --evidence $(EV) > /dev/null; $(ok)
	CI=true $(BIN)/cageverify record --id EV-property-tests --kind property_tests --about rules=cageverify/rules.py --about suites=property_tests -- python -m pytest -q property_tests > /dev/null; $(ok)
	$(BIN)/cageverify record --id EV-mutation --kind mutation --about rules=cageverify/rules.py --about suites=property_tests -- python bench/mutation.py --jobs 2 > /dev/null; $(ok)
	$(BIN)/cageverify record --id EV-backend-agreement --kind backend_agreement --about rules=cageverify/rules.py --about kernel=cageverify/kernel.py --about graph=cageverify/graph.py --about ops=cageverify/ops.py -- python -m pytest -q tests/test_backends.py > /dev/null; $(ok)
	$(BIN)/cageverify envelope -o proofs/kuutti2021/envelope --evidence $(EV) > /dev/null; $(ok3)
	$(BIN)/cageverify rss --evidence $(EV) > /dev/null; $(ok)
	$(BIN)/python -c "from cageverify import records; records.train('$(EV)', '$(DDPG_SC)/seed0', 'training/ddpg_sc.toml', command=['cageverify', 'train', 'training/ddpg_sc.toml', '--seed', '0', '-o', '$(DDPG_SC)/seed0'])"
	$(BIN)/cageverify evaluate naturalistic $(DDPG_SC)/seed0/policy $(DDPG_SC)/seed1/policy $(DDPG_SC)/seed2/policy -o $(CAMP)/sc-nat --evidence $(EV) > /dev/null; $(ok)
	$(BIN)/cageverify evaluate naturalistic $(DDPG_SC)/seed0/policy --cage -o $(CAMP)/sc-nat-caged --evidence $(EV) > /dev/null; $(ok)
	$(BIN)/cageverify audit $(CAMP)/sc-nat-caged/*/traces/*.parquet --digests $(CAMP)/sc-nat-caged/audit.json --evidence $(EV) > /dev/null; $(ok)
	$(BIN)/cageverify evaluate adversarial $(DDPG_SC)/seed0/policy --episodes 1000 -o $(CAMP)/sc-adv --evidence $(EV) > /dev/null; $(ok)
	$(BIN)/cageverify evaluate ncap $(DDPG_SC)/seed0/policy -o $(CAMP)/sc-ncap --evidence $(EV) > /dev/null; $(ok)

report: $(STAMP)
	$(BIN)/cageverify report build -o reports/safety_case.pdf; $(ok)

# EV-audit cites the digests of the caged campaign's traces (campaigns/sc-nat-caged/audit.json), not the
# traces (not committed): regenerate them bit for bit (the campaign also rewrites its summaries, the same
# bytes when nothing changed) and check each against its digest; exit 1 unless EV-audit is supported
check-traces: $(STAMP)
	$(BIN)/cageverify evaluate naturalistic $(DDPG_SC)/seed0/policy --cage -o $(CAMP)/sc-nat-caged > /dev/null; $(ok)
	$(BIN)/cageverify report check --id EV-audit
