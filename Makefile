# capsid: `make fig5` (stage one and Figs 5.1-5.4), `make test` (Rust tests + Python mesh checks).
# The figures the README shows are copied into docs/ by the target that makes them (fig5, fig7,
# chart), so every image in docs/ is one a make target regenerates.
CARGO ?= cargo
BIN := target/release/capsid
VENV := .venv
PY := $(VENV)/bin/python
FIG5_SCENES := n42 n92 n162 n252 n362 n73
# Small stage-two scenes for the Python checks: run : stage-one test scene it starts from.
TEST2_RUNS := ddl32:t32 conv_h06:t32 conv_h12:t32

# The figures of each target that the README and docs/results.md show.
DOCS_FIG5 := fig5_1.png fig5_2.svg fig5_3.png fig5_4.svg
DOCS_FIG7 := fig7_1.png fig7_2.png fig7_3.png fig7_4.png fig7_5.svg fig7_6.png

# stage-two run : stage-one artifact it starts from (stages/fig7_s1_<n>.json). Fig 7.3 (342
# particles, ~25 min) is last, so an interrupted run has the small figures done.
FIG7_RUNS := fig7_1:n32 fig7_2_n6:n6 fig7_2_n9:n9 fig7_2_n12:n12 fig7_4:n9 fig7_6_n9:n9 fig7_6_n12:n12 fig7_6_n32:n32 fig7_6_n93:n93 fig7_3:n344

.PHONY: all build fig5 fig7 fig7-large chart study study-kappa study-shape test test-rust test-verify verify bench lint clean-data

all: build

build:
	$(CARGO) build --release

# Stage one for the icosahedral N = 42 ... 362 and the 73-particle sphere, then the figures.
fig5: build
	@mkdir -p data/fig5
	@for s in $(FIG5_SCENES); do \
	  $(BIN) pfc --scene stages/fig5_$$s.json --out data/fig5/$$s > data/fig5_$$s.log 2>&1 || { cat data/fig5_$$s.log; exit 1; }; \
	  sed -n 1,3p data/fig5_$$s.log; \
	done
	$(BIN) fig5 --data data/fig5
	cp $(addprefix data/fig5/,$(DOCS_FIG5)) docs/

# Stage one then stage two for the Fig 7 scenes; a run whose output is newer than its scene (and
# artifact) and was made by this build's numerics (`capsid check-run`) is kept, so an interrupted
# `make fig7` continues where it stopped.
fig7: build
	@mkdir -p data/fig7
	@for pair in $(FIG7_RUNS); do \
	  run=$${pair%%:*}; s1=$${pair##*:}; \
	  a=data/fig7/s1_$$s1/defects.json; \
	  if [ ! -f $$a ] || [ stages/fig7_s1_$$s1.json -nt $$a ]; then \
	    $(BIN) pfc --scene stages/fig7_s1_$$s1.json --out data/fig7/s1_$$s1 > data/fig7/s1_$$s1.log 2>&1 || { cat data/fig7/s1_$$s1.log; exit 1; }; \
	  fi; \
	  o=data/fig7/$$run/summary.json; \
	  if [ ! -f $$o ] || [ stages/$$run.json -nt $$o ] || [ $$a -nt $$o ] || ! $(BIN) check-run $$o > /dev/null; then \
	    echo "stage two: $$run (from $$a)"; \
	    c=data/fig7/$$run/checkpoint.bin; r=""; \
	    if [ -f $$c ] && { [ stages/$$run.json -nt $$c ] || ! $(BIN) check-run $$c > /dev/null; }; then rm $$c; fi; \
	    [ -f $$c ] && r=--resume; \
	    $(BIN) morph --scene stages/$$run.json --from $$a --out data/fig7/$$run $$r > data/fig7/$$run.log 2>&1 || { cat data/fig7/$$run.log; exit 1; }; \
	    tail -n 2 data/fig7/$$run.log | head -n 1; \
	  fi; \
	done
	$(BIN) fig7 --data data/fig7
	cp $(addprefix data/fig7/,$(DOCS_FIG7)) docs/

# Fig 7.3 is part of `make fig7` now; the old name stays as an alias.
fig7-large: fig7

# Speed-versus-accuracy charts, stability map, failure modes: data/chart/*.svg + *.json
# (stage one ~2 min, stage two ~12.5 min on 2 cores).
chart: build
	$(BIN) chart --out data/chart
	$(BIN) chart --stage2 --out data/chart
	@mkdir -p docs/chart
	cp data/chart/*.svg docs/chart/
	cp data/chart/README.md docs/chart.md

# Size study (docs/study.md states the costs): stage one, the R* search of each scene (14.4 min on
# 2 cores, N = 812 alone 7.8 min); then stage two on those states, `make study-shape` with its
# default scenes (asphericity against N); then the figures. A search whose rstar.json is newer than
# its scene is kept, and so is a finished stage-two run, so an interrupted `make study` continues
# where it stopped.
STUDY_SCENES := stages/study/rstar_n32.json $(foreach n,42 92 162 252 362,stages/fig5_n$(n).json) stages/study/rstar_n812.json
DOCS_STUDY := study_de.svg study_dg.svg study_rstar.svg
study: build
	@mkdir -p data/study
	@for s in $(STUDY_SCENES); do \
	  n=$$(basename $$s .json); o=data/study/rstar_$${n#rstar_}; \
	  if [ ! -f $$o/rstar.json ] || [ $$s -nt $$o/rstar.json ]; then \
	    echo "R* search: $$s"; \
	    $(BIN) rstar --scene $$s --out $$o > $$o.log 2>&1 || { cat $$o.log; exit 1; }; \
	    head -n 1 $$o.log; \
	  fi; \
	done
	@sf=0; $(MAKE) --no-print-directory study-shape || sf=1; \
	$(BIN) study --data data/study && cp $(addprefix data/study/,$(DOCS_STUDY)) docs/ || exit 1; \
	if [ $$sf = 1 ]; then echo "study: the shape study failed (above); the size study is drawn"; exit 1; fi

# The interface-width limit (opt-in, not part of `make study`: 62 min of CPU, 1 h 35 min wall on
# the shared 2-core machine, the κ = 0.3 DDL run 37 min of CPU of it; docs/study.md): the Fig 7.1 (DDL, N = 32) and Fig 7.6 N = 9 (VBS) scenes at κ = h = 0.6,
# 0.42, 0.3 into data/study/kappa/<scene>, then study_kappa.{svg,png,json}. Keep/resume as in
# `make fig7`: a run whose summary.json is newer than its scene and artifact and made by this
# build's numerics (`capsid check-run`) is kept, such a checkpoint resumes. A failed run does not stop the others (an empty run
# directory it leaves is removed); the figure is drawn from the finished ones (the failed are
# listed as unfinished) and the target then fails.
KAPPA_RUNS := $(foreach s,fig7_6_n9:n9 fig7_1:n32,$(foreach k,0.6 0.42 0.3,$(word 1,$(subst :, ,$(s)))_k$(k):$(word 2,$(subst :, ,$(s)))))
KAPPA_S1 := data/fig7/s1_n9/defects.json data/fig7/s1_n32/defects.json

# A stage-one artifact of the Fig 7 scenes, remade when its scene is newer (as `make fig7` does).
data/fig7/s1_%/defects.json: stages/fig7_s1_%.json | build
	@mkdir -p data/fig7
	$(BIN) pfc --scene $< --out data/fig7/s1_$* > data/fig7/s1_$*.log 2>&1 || { cat data/fig7/s1_$*.log; exit 1; }

# One stage-two run of the study targets, in their shell loop: scene $$sc, artifact $$a, output
# $$d (log $$d.log), name $$run. Kept when its summary.json is newer than scene and artifact and
# made by this build's numerics (`capsid check-run`); such a checkpoint resumes, any other is
# dropped. A failed run is added to $$failed (an empty run directory it leaves is removed).
STAGE2_RUN = o=$$d/summary.json; \
  if [ ! -f $$o ] || [ $$sc -nt $$o ] || [ $$a -nt $$o ] || ! $(BIN) check-run $$o > /dev/null; then \
    echo "stage two: $$run (from $$a)"; \
    c=$$d/checkpoint.bin; r=""; \
    if [ -f $$c ] && { [ $$sc -nt $$c ] || [ $$a -nt $$c ] || ! $(BIN) check-run $$c > /dev/null; }; then rm $$c; fi; \
    [ -f $$c ] && r=--resume; \
    if $(BIN) morph --scene $$sc --from $$a --out $$d $$r > $$d.log 2>&1; then \
      tail -n 2 $$d.log | head -n 1; \
    else \
      tail -n 1 $$d.log; failed="$$failed $$run"; rmdir $$d 2>/dev/null || true; \
    fi; \
  fi

study-kappa: build $(KAPPA_S1)
	@mkdir -p data/study/kappa
	@failed=""; for pair in $(KAPPA_RUNS); do \
	  run=$${pair%%:*}; s1=$${pair##*:}; \
	  a=data/fig7/s1_$$s1/defects.json; sc=stages/study/kappa/$$run.json; d=data/study/kappa/$$run; \
	  $(STAGE2_RUN); \
	done; \
	$(BIN) study --data data/study --kappa && cp data/study/study_kappa.svg docs/ || exit 1; \
	if [ -n "$$failed" ]; then echo "study-kappa: failed:$$failed (see data/study/kappa/<run>.log)"; exit 1; fi

# Asphericity against N, both stiffness models (its default scenes are part of `make study`; the
# *_large* ones are opt-in: SHAPE_SCENES="vbs_n162_large ..."): each scene
# stages/study/shape/<model>_n<N>[_<suffix>].json runs from the stage-one state at R*(N), the
# artifact of the R* search data/study/rstar_n<N> or data/study/rstar_fig5_n<N> (the search is
# run first, from stages/study/rstar_n<N>.json or stages/fig5_n<N>.json, when neither exists),
# into data/study/shape/<scene> (log data/study/shape/<scene>.log); then study_shape*.{svg,png},
# study_shapes.{svg,png} and study_shape.json. SHAPE_SCENES picks scenes (paths or names; default
# all but those named *_large*). Keep/resume as in `make study-kappa`; a failed run does not stop
# the others, the figure is drawn from the finished ones and the target then fails naming it.
SHAPE_SCENES ?= $(foreach s,$(wildcard stages/study/shape/*.json),$(if $(findstring _large,$(notdir $(s))),,$(s)))
DOCS_SHAPE := study_shape.svg study_shapes.png study_shape_delta.svg

study-shape: build
	@mkdir -p data/study/shape
	@[ -n "$(strip $(SHAPE_SCENES))" ] || { echo "study-shape: no scenes (stages/study/shape/*.json, or SHAPE_SCENES=...)"; exit 1; }
	@failed=""; for s in $(SHAPE_SCENES); do \
	  case $$s in */*) sc=$$s;; *) sc=stages/study/shape/$${s%.json}.json;; esac; \
	  run=$$(basename $$sc .json); rest=$${run#*_n}; n=$${rest%%_*}; model=$${run%%_n*}; \
	  if [ ! -f $$sc ]; then echo "study-shape: $$run: no scene $$sc"; failed="$$failed $$run"; continue; fi; \
	  case "$$model:$$n" in ddl:*|vbs:*) ;; *) echo "study-shape: $$sc: not named <ddl|vbs>_n<N>[_<suffix>].json"; failed="$$failed $$run"; continue;; esac; \
	  case $$n in ''|*[!0-9]*) echo "study-shape: $$sc: not named <ddl|vbs>_n<N>[_<suffix>].json"; failed="$$failed $$run"; continue;; esac; \
	  rs=""; for d in data/study/rstar_n$$n data/study/rstar_fig5_n$$n; do [ -f $$d/rstar.json ] && { rs=$$d; break; }; done; \
	  if [ -z "$$rs" ]; then \
	    if [ -f stages/study/rstar_n$$n.json ]; then ss=stages/study/rstar_n$$n.json; rs=data/study/rstar_n$$n; \
	    elif [ -f stages/fig5_n$$n.json ]; then ss=stages/fig5_n$$n.json; rs=data/study/rstar_fig5_n$$n; \
	    else echo "study-shape: $$run: no R* search for N = $$n (no data/study/rstar_n$$n, data/study/rstar_fig5_n$$n, stages/study/rstar_n$$n.json or stages/fig5_n$$n.json)"; failed="$$failed $$run"; continue; fi; \
	    echo "R* search: $$ss"; \
	    $(BIN) rstar --scene $$ss --out $$rs > $$rs.log 2>&1 || { tail -n 1 $$rs.log; failed="$$failed $$run"; continue; }; \
	    head -n 1 $$rs.log; \
	  fi; \
	  a=$$($(BIN) study --artifact-of $$rs) || { failed="$$failed $$run"; continue; }; \
	  d=data/study/shape/$$run; \
	  $(STAGE2_RUN); \
	done; \
	if $(BIN) study --data data/study --shape; then \
	  for f in $(DOCS_SHAPE); do [ ! -f data/study/$$f ] || cp data/study/$$f docs/; done; \
	else failed="$$failed (capsid study --shape)"; fi; \
	if [ -n "$$failed" ]; then echo "study-shape: failed:$$failed (see data/study/shape/<run>.log)"; exit 1; fi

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
	@rm -rf data/test && mkdir -p data/test/stage1
	@for s in stages/test/*.json; do \
	  n=$$(basename $$s .json); \
	  $(BIN) pfc --scene $$s --out data/test/stage1/$$n > data/test/stage1/$$n.log 2>&1 || { cat data/test/stage1/$$n.log; exit 1; }; \
	done
	@mkdir -p data/test/stage2
	@for pair in $(TEST2_RUNS); do \
	  run=$${pair%%:*}; s1=$${pair##*:}; \
	  $(BIN) morph --scene stages/test2/$$run.json --from data/test/stage1/$$s1/defects.json --out data/test/stage2/$$run > data/test/stage2/$$run.log 2>&1 || { cat data/test/stage2/$$run.log; exit 1; }; \
	done
	CAPSID_BIN=$(BIN) $(PY) -m pytest verify -q --stage1-dir data/test/stage1 --stage2-dir data/test/stage2

verify: $(VENV)/.installed
	$(PY) verify/report.py data/fig5 $(wildcard data/fig7)

# Stage one (capsid, then the fair SciPy baseline on the same meshes: the stabilised scheme's
# constant matrix factorised once by splu), then stage two.
bench: build $(VENV)/.installed
	$(CARGO) bench --bench stage1
	@echo
	$(PY) verify/bench_stage1_scipy.py target/bench-stage1/capsid.json target/bench-stage1/r11_random target/bench-stage1/n362
	$(CARGO) bench --bench stage2

lint:
	$(CARGO) fmt --check
	$(CARGO) clippy --all-targets -- -D warnings

clean-data:
	rm -rf data/fig5 data/fig7 data/test data/chart
