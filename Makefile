# capsid: `make fig5` (stage one and Figs 5.1-5.4), `make test` (Rust tests + Python mesh checks).
CARGO ?= cargo
BIN := target/release/capsid
VENV := .venv
PY := $(VENV)/bin/python
FIG5_SCENES := n42 n92 n162 n252 n362 n73

.PHONY: all build fig5 test test-rust test-verify verify bench lint clean-data

all: build

build:
	$(CARGO) build --release

# Stage one for the icosahedral N = 42 ... 362 and the 73-particle sphere, then the figures.
fig5: build
	@for s in $(FIG5_SCENES); do \
	  $(BIN) pfc --scene stages/fig5_$$s.json --out data/fig5/$$s > data/fig5_$$s.log 2>&1 || { cat data/fig5_$$s.log; exit 1; }; \
	  sed -n 1,3p data/fig5_$$s.log; \
	done
	$(BIN) fig5 --data data/fig5

$(VENV)/.installed: verify/requirements.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -r verify/requirements.txt
	touch $@

test: test-rust test-verify

test-rust:
	$(CARGO) test --release

# Small stage-one scenes made for testing, then the independent Python checks on their meshes.
test-verify: build $(VENV)/.installed
	@mkdir -p data/test/stage1
	@for s in stages/test/*.json; do \
	  n=$$(basename $$s .json); \
	  $(BIN) pfc --scene $$s --out data/test/stage1/$$n > data/test/stage1/$$n.log 2>&1 || { cat data/test/stage1/$$n.log; exit 1; }; \
	done
	$(PY) -m pytest verify -q --stage1-dir data/test/stage1

verify: $(VENV)/.installed
	$(PY) verify/report.py data/fig5 $(wildcard data/fig7)

bench: build
	$(CARGO) bench --bench stage1

lint:
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings

clean-data:
	rm -rf data/fig5 data/test
