# DiffTetris: every step of the pipeline and every row of the paper's Table 1.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
DT      := $(BIN)/difftetris
DB      ?= runs.db
EPISODES ?= 100
SEED    ?= 0
WORKERS ?= 1
BACKEND ?= local
RAY_ADDRESS ?=
MAX_STEPS ?= 2000
FLAGS   ?=
DATA    ?= data/teacher.npz
PIPEDB  ?= data/pipeline.db

.PHONY: install test eval lint data denoiser dqn table figures smoke docs-table bench clean browser-deps \
	data-v2 denoiser-v2 table-v2 \
	row-nomask-heur row-mask-heur row-mask-heur-k16 row-mask-heur-k32 row-mask-heur-h4 \
	row-mask-dqn-h8 row-mask-dqn-h4 row-mask-hybrid

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $@

install: $(VENV)/.installed

# The whole suite. The replay page's browser tests need chromium and Playwright: `make test`
# installs what is missing first (make browser-deps: chromium from apt where we are root),
# and where it cannot, those tests skip and one line after pytest's summary says which and
# why (DIFFTETRIS_REQUIRE_BROWSER=1, as in .ci/run, makes them fail instead).
PYTEST        ?= $(BIN)/pytest -q
BROWSER_LOG   ?= scratch/browser-deps.log
BROWSER_TESTS := $(sort $(wildcard tests/*/*_browser.py))
test: install
	@if [ ! -x $(CHROMIUM) ] || ! $(BIN)/python -c "import playwright.sync_api" 2>/dev/null; then \
		mkdir -p $(dir $(BROWSER_LOG)); \
		echo "make test: installing the replay page's browser (make browser-deps; log: $(BROWSER_LOG))"; \
		$(MAKE) --no-print-directory browser-deps >$(BROWSER_LOG) 2>&1 || true; \
	fi
	@export DIFFTETRIS_CHROMIUM=$${DIFFTETRIS_CHROMIUM:-$(CHROMIUM)}; $(PYTEST); rc=$$?; \
	why=$$($(BIN)/python -c "import sys; sys.path[:0] = ['tests']; \
		from analysis.test_replay_browser import missing_browser; print(missing_browser() or '')"); \
	if [ -n "$$why" ] && [ "$$DIFFTETRIS_REQUIRE_BROWSER" != 1 ]; then \
		echo "make test: skipped the replay page's browser tests ($(BROWSER_TESTS)): $$why;" \
			"$$(tail -n 1 $(BROWSER_LOG) 2>/dev/null)"; \
	fi; \
	exit $$rc

lint: install
	$(BIN)/ruff check .

# The main job: the diffusion planner on the shipped checkpoints, a few episodes.
eval: install
	$(DT) eval --K 64 --H 4 --rerank heuristic --episodes 3 --max-steps 300 --db $(DB) --label main-job

# ---------------------------------------------------------------- pipeline (shipped weights)
# Each product is a file target with its real inputs: on a fresh clone (no data/), `make
# denoiser` makes its dataset first and then trains over the shipped checkpoint; with the
# dataset newer than the checkpoint it retrains, else it is up to date. The critic has no
# input file: `make -B dqn` retrains it. The venv is an order-only prerequisite, so a
# reinstall never retrains anything.
WEIGHTS     := difftetris_cli/weights
DENOISER_V1 := $(WEIGHTS)/denoiser.safetensors
DENOISER_V2 := $(WEIGHTS)/denoiser_v2.safetensors
DQN_CKPT    := $(WEIGHTS)/dqn.safetensors

data: $(DATA)
$(DATA): | $(VENV)/.installed
	mkdir -p $(dir $@)
	$(DT) gen-data --episodes 200 --variant loose --horizon 8 --expert-eval heuristic --seed 0 \
		--workers 2 --out $@ --db $(PIPEDB)

denoiser: $(DENOISER_V1)
$(DENOISER_V1): $(DATA) | $(VENV)/.installed
	$(DT) train-denoiser --arch maskgit --data $(DATA) --out $@ \
		--epochs 10 --batch-size 256 --lr 1e-3 --threads 1 --seed 0 --db $(PIPEDB)

dqn: $(DQN_CKPT)
$(DQN_CKPT): | $(VENV)/.installed
	$(DT) train-dqn --out $@ --db $(PIPEDB)

# The causal model (shipped as v2): an El-Tetris teacher, every episode kept (all 150 reach
# the 2000 cap), windows with the piece of every position.
DATA_V2 ?= data/teacher_v2.npz
data-v2: $(DATA_V2)
$(DATA_V2): | $(VENV)/.installed
	mkdir -p $(dir $@)
	$(DT) gen-data --episodes 150 --variant loose --top-pct 100 --horizon 8 --expert-eval eltetris \
		--seed 0 --workers 2 --out $@ --db $(PIPEDB)

denoiser-v2: $(DENOISER_V2)
$(DENOISER_V2): $(DATA_V2) | $(VENV)/.installed
	$(DT) train-denoiser --arch causal --data $(DATA_V2) --out $@ \
		--epochs 8 --batch-size 512 --lr 1e-3 --threads 2 --seed 0 --db $(PIPEDB)

# ---------------------------------------------------------------- the eight rows (DESIGN §8)
# BACKEND=ray [RAY_ADDRESS=host:port|auto] plays the episodes on Ray (docs/cluster.md).
ROW = $(DT) eval --episodes $(EPISODES) --seed $(SEED) --workers $(WORKERS) --max-steps $(MAX_STEPS) \
	--S 8 --tau 1.0 --backend $(BACKEND) $(if $(RAY_ADDRESS),--address $(RAY_ADDRESS)) --db $(DB) \
	$(FLAGS)

# The paper's rows pin the paper's denoiser (v1), whatever eval's default is.
ROW_V1 = $(ROW) --denoiser v1

row-nomask-heur: install
	$(ROW_V1) --constraint none --rerank heuristic --H 8 --K 64 --label "No Mask + Heur"
row-mask-heur: install
	$(ROW_V1) --constraint mask --rerank heuristic --H 8 --K 64 --label "Mask + Heur"
row-mask-heur-k16: install
	$(ROW_V1) --constraint mask --rerank heuristic --H 8 --K 16 --label "Mask + Heur (K=16)"
row-mask-heur-k32: install
	$(ROW_V1) --constraint mask --rerank heuristic --H 8 --K 32 --label "Mask + Heur (K=32)"
row-mask-heur-h4: install
	$(ROW_V1) --constraint mask --rerank heuristic --H 4 --K 64 --label "Mask + Heur (H=4)"
row-mask-dqn-h8: install
	$(ROW_V1) --constraint mask --rerank dqn --H 8 --K 64 --label "Mask + DQN (H=8)"
row-mask-dqn-h4: install
	$(ROW_V1) --constraint mask --rerank dqn --H 4 --K 64 --label "Mask + DQN (H=4)"
row-mask-hybrid: install
	$(ROW_V1) --constraint mask --rerank hybrid --alpha 0.05 --H 8 --K 64 --label "Mask + Hybrid"

ROWS := row-nomask-heur row-mask-heur row-mask-heur-k16 row-mask-heur-k32 row-mask-heur-h4 \
	row-mask-dqn-h8 row-mask-dqn-h4 row-mask-hybrid

table: $(ROWS)
	$(DT) report --db $(DB) --format markdown

# ---------------------------------------------------------------- the same eight on v2
# v2 decodes the known pieces by beam search without replacement and scores each candidate in
# expectation over FUTURES imagined futures; `none` turns the feasibility mask off (an
# infeasible sampled action makes a plan unusable). The labels say v2.
FUTURES ?= 1
ROW_V2 = $(ROW) --denoiser v2 --futures $(FUTURES)

row-v2-nomask-heur: install
	$(ROW_V2) --constraint none --rerank heuristic --H 8 --K 64 --label "v2 No Mask + Heur"
row-v2-mask-heur: install
	$(ROW_V2) --constraint mask --rerank heuristic --H 8 --K 64 --label "v2 Mask + Heur"
row-v2-mask-heur-k16: install
	$(ROW_V2) --constraint mask --rerank heuristic --H 8 --K 16 --label "v2 Mask + Heur (K=16)"
row-v2-mask-heur-k32: install
	$(ROW_V2) --constraint mask --rerank heuristic --H 8 --K 32 --label "v2 Mask + Heur (K=32)"
row-v2-mask-heur-h4: install
	$(ROW_V2) --constraint mask --rerank heuristic --H 4 --K 64 --label "v2 Mask + Heur (H=4)"
row-v2-mask-dqn-h8: install
	$(ROW_V2) --constraint mask --rerank dqn --H 8 --K 64 --label "v2 Mask + DQN (H=8)"
row-v2-mask-dqn-h4: install
	$(ROW_V2) --constraint mask --rerank dqn --H 4 --K 64 --label "v2 Mask + DQN (H=4)"
row-v2-mask-hybrid: install
	$(ROW_V2) --constraint mask --rerank hybrid --alpha 0.05 --H 8 --K 64 --label "v2 Mask + Hybrid"

ROWS_V2 := row-v2-nomask-heur row-v2-mask-heur row-v2-mask-heur-k16 row-v2-mask-heur-k32 \
	row-v2-mask-heur-h4 row-v2-mask-dqn-h8 row-v2-mask-dqn-h4 row-v2-mask-hybrid

.PHONY: $(ROWS_V2)
table-v2: $(ROWS_V2)
	$(DT) report --db $(DB) --format markdown --all

# ---------------------------------------------------------------- playing for the score
# The score-seeking teacher (--expert-eval tetris; docs/teacher.md): `make teacher-weights`
# reruns its cross-entropy search and rewrites the committed weights; its data and the
# causal plan model trained on it (shipped as `tetris`, fine-tuned from v2) are file targets
# below; `make table-score` plays the score-seeking configurations (20 episodes at the cap
# by default, on the seed SEED) and prints the report.
TETRIS_WEIGHTS  := difftetris_cli/game/tetris_weights.json
DATA_TETRIS     ?= data/teacher_tetris.npz
TETRIS_EPISODES ?= 50
DENOISER_TETRIS := $(WEIGHTS)/denoiser_tetris.safetensors
SCORE_EPISODES  ?= 20

teacher-weights: install
	$(BIN)/python benchmarks/tune_teacher.py --seed 0 --population 16 --iterations 10 \
		--episodes 3 --length 400 --workers 2
	$(BIN)/python benchmarks/tune_teacher.py --validate $(TETRIS_WEIGHTS) --val-episodes 20 \
		--val-expectimax 0 16 --workers 2

# `make band-weights` reruns the guard band's search of docs/horizon.md section 13 (about
# 32 min on 2 workers) and rewrites tetris_band_weights.json (`--tetris-weights band`)
band-weights: install
	$(BIN)/python benchmarks/tune_teacher.py --band --seed 21 --population 16 --iterations 10 \
		--episodes 12 --length 2000 --search-expectimax 16 --expectimax 16 \
		--start difftetris_cli/game/tetris_surface_weights.json --set g.small_clear=0 \
		--set high_stack=16 --set guard_stack=13 --start-scale 0.5 --death-cost 0 --workers 2 \
		--choose mean --out difftetris_cli/game/tetris_band_weights.json

# `make fitted-weights` fits the value of docs/horizon.md section 15 on rollouts of the
# `surface` teacher (about 30 min of rollouts on 2 workers) and rewrites
# tetris_fitted_weights.json (`--tetris-weights fitted`) and, refitted without the column
# heights' terms, tetris_fitted_fast_weights.json (`fitted-fast`, section 16). Its boards
# come from FIT_RUNS in FIT_DB: the H = 4 search planner's runs of seeds 1-3 there (`make row-search-h4
# DB=data/horizon.db SCORE_EPISODES=20 WORKERS=2 SEED=S` plays one; pass their ids or labels).
FIT_DB   ?= data/horizon.db
FIT_RUNS ?= eval-20261224T001531-4a09c3 eval-20261224T002210-1e9f0d eval-20261224T004423-5f9165
fitted-weights: install
	$(BIN)/python benchmarks/fitted_value.py --db $(FIT_DB) $(foreach r,$(FIT_RUNS),--label $(r)) \
		--boards 2000 --siblings 4 --futures 4 --length 100 --workers 2 \
		--save data/fitted_value_rollouts.npz --out data/fitted_value_d4000.json
	$(BIN)/python benchmarks/fitted_value.py --load data/fitted_value_rollouts.npz --death 0 \
		--out difftetris_cli/game/tetris_fitted_weights.json
	$(BIN)/python benchmarks/fitted_value.py --load data/fitted_value_rollouts.npz --death 0 \
		$(FIT_DROP) --out difftetris_cli/game/tetris_fitted_fast_weights.json

# `make fitted-round2` is the second round of docs/horizon.md section 16: rollouts of the
# `fitted-fast` teacher (about 22 min on 2 workers) from the `fitted-fast` H = 4 planner's
# runs of seeds 1-3 (FIT2_RUNS in FIT_DB), refitted without the column heights' terms into
# data/fitted_r2.json (not shipped: it does not pay)
FIT2_RUNS ?= eval-20261224T080833-b2252b eval-20261224T081151-464c2b eval-20261224T081454-f07a09
FIT_DROP  := --drop misfits --drop bumpiness --drop height_excess_sq
fitted-round2: install
	$(BIN)/python benchmarks/fitted_value.py --db $(FIT_DB) $(foreach r,$(FIT2_RUNS),--label $(r)) \
		--weights fitted-fast --boards 2000 --siblings 4 --futures 4 --length 100 --workers 2 \
		$(FIT_DROP) --save data/fitted_r2_rollouts.npz --out data/fitted_r2_d4000.json
	$(BIN)/python benchmarks/fitted_value.py --load data/fitted_r2_rollouts.npz --death 0 \
		--weights fitted-fast $(FIT_DROP) --out data/fitted_r2.json

data-tetris: $(DATA_TETRIS)
$(DATA_TETRIS): $(TETRIS_WEIGHTS) | $(VENV)/.installed
	mkdir -p $(dir $@)
	$(DT) gen-data --episodes $(TETRIS_EPISODES) --variant loose --top-pct 100 --horizon 8 \
		--expert-eval tetris --seed 0 --workers 2 --out $@ --db $(PIPEDB)

denoiser-tetris: $(DENOISER_TETRIS)
$(DENOISER_TETRIS): $(DATA_TETRIS) | $(VENV)/.installed
	$(DT) train-denoiser --arch causal --init v2 --data $(DATA_TETRIS) --out $@ \
		--epochs 6 --batch-size 512 --lr 5e-4 --warmup-steps 100 --threads 2 --seed 0 \
		--db $(PIPEDB)

# The points critic: double DQN on the game's points (--reward points: DESIGN §1's reward
# with §6's board terms as shaping), gamma 0.97, a quarter of every batch from the
# teacher's steps (--demos); shipped as `--dqn points`, the leaf value of the mpc rows.
DQN_POINTS := $(WEIGHTS)/dqn_points.safetensors

dqn-points: $(DQN_POINTS)
$(DQN_POINTS): $(DATA_TETRIS) | $(VENV)/.installed
	$(DT) train-dqn --reward points --gamma 0.97 --demos $(DATA_TETRIS) --demo-fraction 0.25 \
		--out $@ --db $(PIPEDB)

ROW_SCORE = $(DT) eval --episodes $(SCORE_EPISODES) --seed $(SEED) --workers $(WORKERS) \
	--max-steps $(MAX_STEPS) --backend $(BACKEND) $(if $(RAY_ADDRESS),--address $(RAY_ADDRESS)) \
	--db $(DB) $(FLAGS)
ROWS_SCORE := row-score-h8 row-score-h2 row-score-h8-m4 row-score-h8-leaf row-score-h8-expectimax \
	row-score-h2-expectimax row-score-h2-expectimax-k128 row-score-mpc-h2 row-score-mpc-h8 row-score-mpc-h8-leaf \
	row-score-critic-points row-score-teacher row-score-eltetris row-score-critic row-score-v2 row-score-v2-h2 row-score-v2-h8

row-score-h8: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank score --label "Score (H=8)"
row-score-h2: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 2 --rerank score --label "Score (H=2)"
row-score-h8-m4: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank score --futures 4 \
		--label "Score (H=8, M=4)"
row-score-h8-leaf: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank score --tail leaf \
		--label "Score (H=8, leaf tail)"
row-score-h8-expectimax: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank score --tail expectimax \
		--label "Score (H=8, expectimax)"
row-score-h2-expectimax: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 2 --rerank score --tail expectimax \
		--label "Score (H=2, expectimax)"
row-score-h2-expectimax-k128: install
	$(ROW_SCORE) --denoiser tetris --K 128 --H 2 --rerank score --tail expectimax \
		--label "Score (H=2, expectimax, K=128)"
row-score-mpc-h2: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 2 --rerank mpc --dqn points --gamma 0.97 \
		--label "MPC, points critic (H=2)"
row-score-mpc-h8: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank mpc --dqn points --gamma 0.97 \
		--label "MPC, points critic (H=8)"
row-score-mpc-h8-leaf: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank mpc --dqn points --gamma 0.97 \
		--tail leaf --label "MPC, points critic (H=8, leaf)"
row-score-critic-points: install
	$(ROW_SCORE) --planner dqn --dqn points --label "Greedy points critic"
row-score-teacher: install
	$(ROW_SCORE) --planner expert --expert-eval tetris --label "Teacher (tetris)"
row-score-eltetris: install
	$(ROW_SCORE) --planner expert --expert-eval eltetris --label "El-Tetris expert"
row-score-critic: install
	$(ROW_SCORE) --planner dqn --label "Greedy critic"
row-score-v2: install
	$(ROW_SCORE) --denoiser v2 --K 64 --H 4 --rerank eltetris --label "v2 (El-Tetris rerank, H=4)"
row-score-v2-h2: install
	$(ROW_SCORE) --denoiser v2 --K 64 --H 2 --rerank eltetris --label "v2 (El-Tetris rerank, H=2)"
row-score-v2-h8: install
	$(ROW_SCORE) --denoiser v2 --K 64 --H 8 --rerank eltetris --label "v2 (El-Tetris rerank, H=8)"

.PHONY: teacher-weights band-weights fitted-weights fitted-round2 data-tetris denoiser-tetris dqn-points table-score $(ROWS_SCORE)
table-score: $(ROWS_SCORE)
	$(DT) report --db $(DB) --format markdown --all

# ---------------------------------------------------------------- the value of the future
# docs/horizon.md. `make value-data` plays the shipped score planner on seed 100 (never an
# evaluation seed) into data/value.db; `make improve ROUNDS=N` plays N rounds of policy
# improvement on top of them (round 0 is value-data's run; round r fits V, the points of
# the next 40 placements, on rounds < r and plays --rerank value with it; every round's
# eval, train-value and improve runs land in data/value.db); `make value` fits V on round 0
# and rounds 1..VALUE_ROUNDS and ships it with its calibration figure: the shipped file is
# `make value-data improve ROUNDS=23 value` (round 23's V). `make table-value` plays the
# value planner's horizon grid and its references on SEED (20 episodes at the cap).
VALUE_DB       ?= data/value.db
VALUE_EPISODES ?= 14
VALUE_LABEL    := round0 score H2 seed100
VALUE_CKPT     := $(WEIGHTS)/value.safetensors
ROUNDS         ?= 1
VALUE_ROUNDS   ?= 22
ROUND_EPISODES ?= 8
ROUND_H        ?= 2

value-data: | $(VENV)/.installed
	mkdir -p $(dir $(VALUE_DB))
	$(DT) eval --denoiser tetris --K 64 --H 2 --rerank score --tail expectimax \
		--episodes $(VALUE_EPISODES) --max-steps 2000 --seed 100 --workers $(WORKERS) \
		--db $(VALUE_DB) --label "$(VALUE_LABEL)"

value: $(VALUE_CKPT)
$(VALUE_CKPT): | $(VENV)/.installed
	$(DT) train-value --from-db $(VALUE_DB) --label "$(VALUE_LABEL)" \
		$(foreach r,$(shell seq 1 $(VALUE_ROUNDS)),--label "improve round $(r)") \
		--db $(PIPEDB) --out $@ --figure docs/figures/value_calibration.png

improve: install
	$(DT) improve --rounds $(ROUNDS) --base-run "$(VALUE_LABEL)" --episodes $(ROUND_EPISODES) \
		--H $(ROUND_H) --seed 100 --max-steps 2000 --workers $(WORKERS) --backend $(BACKEND) \
		$(if $(RAY_ADDRESS),--address $(RAY_ADDRESS)) --db $(VALUE_DB)
	$(DT) report --db $(VALUE_DB) --all --figures scratch/value-figures
	cp scratch/value-figures/improve_rounds.png docs/figures/

ROW_VALUE = $(ROW_SCORE) --denoiser tetris --K 64 --rerank value --value $(VALUE_CKPT)
row-value-h1: install
	$(ROW_VALUE) --H 1 --label "Value (H=1)"
row-value-h2: install
	$(ROW_VALUE) --H 2 --label "Value (H=2)"
row-value-h4: install
	$(ROW_VALUE) --H 4 --label "Value (H=4)"
row-value-h8: install
	$(ROW_VALUE) --H 8 --label "Value (H=8)"
row-value-h4-tail: install
	$(ROW_VALUE) --H 4 --tail value --label "Value (H=4, value tail)"
row-value-h8-tail: install
	$(ROW_VALUE) --H 8 --tail value --label "Value (H=8, value tail)"
row-value-h4-m4: install
	$(ROW_VALUE) --H 4 --futures 4 --label "Value (H=4, M=4)"
row-value-h4-tail-m4: install
	$(ROW_VALUE) --H 4 --tail value --futures 4 --label "Value (H=4, value tail, M=4)"
row-score-h1: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 1 --rerank score --label "Score (H=1)"
row-score-h4-expectimax: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 4 --rerank score --tail expectimax \
		--label "Score (H=4, expectimax)"
# The rollout rows (docs/horizon.md §7): the best 8 prefixes by the teacher's ply, each
# played on by the teacher's two-piece search without its ply (--tail teacher), M=2.
ROW_ROLLOUT = $(ROW_SCORE) --denoiser tetris --K 64 --futures 2 --rerank score --tail teacher
row-rollout-h4: install
	$(ROW_ROLLOUT) --H 4 --label "Rollout (H=4, M=2)"
row-rollout-h8: install
	$(ROW_ROLLOUT) --H 8 --label "Rollout (H=8, M=2)"
# the long rollout of §8: 14 placements past the known pieces, under 4 futures (the model
# decodes the two known placements only, so H may exceed its trained horizon)
row-rollout-h16-m4: install
	$(ROW_SCORE) --denoiser tetris --K 64 --futures 4 --rerank score --tail teacher --H 16 \
		--label "Rollout (H=16, M=4)"
# The surface evaluation (docs/horizon.md §9: --tetris-weights surface, the shipped weights
# with the rows ready for a tetris paid, holes dearer and the survival mode from 13 rows):
# the teacher, the score planner and the rollout at H=4, M=4 playing by it.
row-surface-teacher: install
	$(ROW_SCORE) --planner expert --expert-eval tetris --tetris-weights surface \
		--label "Teacher (surface)"
row-surface-h2: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 2 --rerank score --tail expectimax \
		--tetris-weights surface --label "Score (H=2, expectimax), surface"
row-surface-rollout-h4: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 4 --futures 4 --rerank score --tail teacher \
		--tetris-weights surface --label "Rollout (H=4, M=4), surface"
row-search-h4: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 4 --rerank score --tail search \
		--tetris-weights surface --label "Search (H=4), surface"
# the value fitted in points without the column heights' terms (docs/horizon.md §16): the
# strongest configuration at the search's cost
row-search-h4-fitted-fast: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 4 --rerank score --tail search \
		--tetris-weights fitted-fast --label "Search (H=4), fitted-fast"
row-search-h2-fitted-fast: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 2 --rerank score --tail search \
		--tetris-weights fitted-fast --label "Search (H=2), fitted-fast"
row-fitted-fast-teacher: install
	$(ROW_SCORE) --planner expert --expert-eval tetris --tetris-weights fitted-fast \
		--label "Teacher (fitted-fast)"
row-search-h2: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 2 --rerank score --tail search \
		--tetris-weights surface --label "Search (H=2), surface"
# three unknown pieces searched (SEARCH_MAX_H): about 12x H=4's decision (docs/horizon.md §11)
row-search-h5: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 5 --rerank score --tail search \
		--tetris-weights surface --label "Search (H=5), surface"
# past H=5: H=4's search, each plan charged its deaths when played on over the imagined
# future's next H-4 pieces (docs/horizon.md §12)
row-search-h8: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --rerank score --tail search \
		--tetris-weights surface --label "Search (H=8), surface"
row-search-h8-m4: install
	$(ROW_SCORE) --denoiser tetris --K 64 --H 8 --futures 4 --rerank score --tail search \
		--tetris-weights surface --label "Search (H=8, M=4), surface"
ROWS_VALUE := row-value-h1 row-value-h2 row-value-h4 row-value-h8 row-value-h4-tail \
	row-value-h8-tail row-value-h4-m4 row-value-h4-tail-m4 row-score-h1 row-score-h4-expectimax \
	row-rollout-h4 row-rollout-h8 row-rollout-h16-m4 row-surface-teacher row-surface-h2 \
	row-surface-rollout-h4 row-search-h2 row-search-h4 row-search-h5 row-search-h8 row-search-h8-m4 \
	row-search-h4-fitted-fast row-search-h2-fitted-fast row-fitted-fast-teacher

.PHONY: value-data value improve table-value $(ROWS_VALUE)
table-value: $(ROWS_VALUE) row-score-teacher row-score-h2-expectimax row-score-eltetris
	$(DT) report --db $(DB) --format markdown --all

figures: install
	$(DT) report --db $(DB) --figures docs/figures

# CI: every row (the paper's, v2's, the score-seeking and the value ones) at 2 episodes x 30
# placements, then the report.
SMOKE_DB ?= scratch/smoke.db
smoke: install
	mkdir -p $(dir $(SMOKE_DB))
	rm -f $(SMOKE_DB) $(SMOKE_DB)-wal $(SMOKE_DB)-shm
	$(MAKE) $(ROWS) $(ROWS_V2) EPISODES=2 MAX_STEPS=30 WORKERS=1 DB=$(SMOKE_DB)
	$(MAKE) $(ROWS_SCORE) SCORE_EPISODES=2 MAX_STEPS=30 WORKERS=1 DB=$(SMOKE_DB)
	$(MAKE) $(ROWS_VALUE) SCORE_EPISODES=2 MAX_STEPS=30 WORKERS=1 DB=$(SMOKE_DB)
	$(DT) report --db $(SMOKE_DB) --format markdown --all

docs-table: install
	$(BIN)/python benchmarks/docs_table.py --db $(DB) --out docs/reproduction_table.md

bench: install
	$(DT) bench --grid --json

clean:
	rm -rf scratch .pytest_cache .ruff_cache

# ---------------------------------------------------------------- the replay page's browser
# tests/analysis/test_replay_browser.py drives Debian's chromium with Playwright for Python.
# Installs what is missing, nothing else: chromium from apt (only where apt-get exists and
# we are root; elsewhere those tests skip unless DIFFTETRIS_REQUIRE_BROWSER=1), Playwright
# into the venv. Playwright's own browser download (`playwright install`) is never used.
CHROMIUM ?= /usr/bin/chromium
browser-deps: install
	@if [ -x $(CHROMIUM) ]; then \
		echo "browser-deps: chromium at $(CHROMIUM)"; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; \
	else \
		echo "browser-deps: no $(CHROMIUM) and no apt-get as root: install chromium yourself" >&2; \
	fi
	@$(BIN)/python -c "import playwright.sync_api" 2>/dev/null || $(BIN)/pip install -q 'playwright==1.66.0'
