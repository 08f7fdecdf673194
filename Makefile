# One-command entry points. Each target sets up .venv first (CPU PyTorch, pinned in constraints.txt).
PYTHON  ?= python3
VENV    ?= .venv
BIN      = $(VENV)/bin
DATA    ?= $(if $(AGCNN_DATA),$(AGCNN_DATA),../shared/datasets/eth_ucy)
ANCHORS ?= $(if $(AGCNN_ANCHORS),$(AGCNN_ANCHORS),$(abspath $(DATA)/../../anchors/social-stgcnn))
# a real machine: TORCH_INDEX=https://download.pytorch.org/whl/cpu installs the CPU build of the pinned torch
# first (from the public index a plain pin pulls the multi-GB CUDA build); empty: pip's configured index
TORCH_INDEX ?=
CITR    ?= $(abspath $(DATA)/../citr)
ALPHAS   = --alpha 0.25 0.5 1.0 --alpha-epochs 20
HEADING_ALPHAS = --alpha 0.25 0.5 1.0 --alpha-epochs 10
SEED_MODELS = results/seed-models

.PHONY: setup demo test lint table benchmark pretrained heading seeds single-path-ablations designs tails on-vehicle on-vehicle-cross report labelling labelling-images

# TrackEval (HOTA in experiment labelling) goes in without its declared dependencies: they ask for
# opencv-python, which clashes with opencv-python-headless; its HOTA code needs numpy and scipy only
$(BIN)/agcnn: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(if $(TORCH_INDEX),$(BIN)/pip install -q -c constraints.txt torch --index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -c constraints.txt -e ".[test]"
	$(BIN)/pip install -q --no-deps trackeval==1.3.0
	touch $@

setup: $(BIN)/agcnn

demo: setup        ## the main job: forecast the built-in demo scene with a shipped model
	$(BIN)/agcnn predict --out results/demo --force

test: setup        ## the test suite (needs the ETH/UCY data at $(DATA))
	AGCNN_DATA=$(DATA) $(BIN)/python -m pytest -q

lint: setup        ## ruff and mypy (what CI runs before the tests)
	$(BIN)/ruff check src tests
	$(BIN)/mypy

# Every training here runs on TRAIN_THREADS PyTorch threads, as the committed models and results were trained: the
# numbers depend on the thread count (reproducible for a seed and thread count; each checkpoint records it).
# `make pretrained`, `make heading` and `make seeds` run their trainings JOBS at a time (one per core): on 2 cores two one-thread
# runs side by side train 1.5x the epochs per second of one two-thread run (README, "Commands").
JOBS ?= $(shell nproc 2>/dev/null || echo 2)
TRAIN_THREADS ?= 1
TRAIN = $(BIN)/agcnn train --data $(DATA) --threads $(TRAIN_THREADS)
# longest first (the α searches), so the last run to start is a short one
PRETRAINED = deterministic equivariant-deterministic probabilistic equivariant-probabilistic stgcnn-probabilistic \
	equivariant-probabilistic-position-nll
HEADING = heading-deterministic heading-probabilistic heading-stgcnn-probabilistic heading-speed-probabilistic
train.deterministic = --head deterministic $(ALPHAS)
train.equivariant-deterministic = --head deterministic --variant equivariant $(ALPHAS)
train.probabilistic = --head probabilistic
train.equivariant-probabilistic = --head probabilistic --variant equivariant
train.stgcnn-probabilistic = --head probabilistic --variant stgcnn
train.equivariant-probabilistic-position-nll = --head probabilistic --variant equivariant --nll-on positions
train.heading-deterministic = --head deterministic --variant heading $(HEADING_ALPHAS)
train.heading-probabilistic = --head probabilistic --variant heading
train.heading-stgcnn-probabilistic = --head probabilistic --variant heading-stgcnn
train.heading-speed-probabilistic = --head probabilistic --variant heading-speed

pretrained: setup  ## retrain the paper's and the equivariant shipped models, all five splits, two runs at a time
	$(MAKE) --no-print-directory -j$(JOBS) $(addprefix train-,$(PRETRAINED))

heading: setup     ## the heading-frame variants (README, "A forecaster worth learning"), training seed 0, shipped
	$(MAKE) --no-print-directory -j$(JOBS) $(addprefix train-,$(HEADING))

.PHONY: $(addprefix train-,$(PRETRAINED) $(HEADING))
$(addprefix train-,$(PRETRAINED) $(HEADING)): train-%: setup
	$(TRAIN) --splits all $(train.$*) --ship

# seed<s>-<name>: the heading line <name> with training seed <s> (seed_of and line_of split the stem <s>-<name>)
SEED_RUNS = $(foreach seed,1 2,$(addprefix seed$(seed)-,$(HEADING)))
seed_of = $(firstword $(subst -, ,$1))
line_of = $(patsubst $(call seed_of,$1)-%,%,$1)
seeds: setup       ## the heading-frame variants with training seeds 1 and 2 → $(SEED_MODELS)/seed{1,2} (seed spread)
	$(MAKE) --no-print-directory -j$(JOBS) $(SEED_RUNS)

.PHONY: $(SEED_RUNS)
$(SEED_RUNS): seed%: setup
	$(TRAIN) --splits all $(train.$(call line_of,$*)) --seed $(call seed_of,$*) --out runs/seed$(call seed_of,$*) \
		--ship-to $(SEED_MODELS)/seed$(call seed_of,$*)

# each split's L_cde α as the shipped heading-deterministic model chose it on validation (agcnn info <split>-heading-deterministic)
SHIPPED_ALPHA = eth:1.0 hotel:0.5 univ:1.0 zara1:1.0 zara2:1.0

single-path-ablations: setup  ## the single path's validation ablations (README table): wider, longer, noisy training, NPA with self (~37 min)
	for run in "width32 --width 32" "120_epochs --epochs 120" "noise_0.02 --augment-noise 0.02" \
			"noise_0.05 --augment-noise 0.05" "npa_self --graph-kernel npa-self"; do \
		set -- $$run; name=$$1; shift; \
		for pair in $(SHIPPED_ALPHA); do \
			$(TRAIN) --splits $${pair%%:*} --head deterministic --variant heading \
				--alpha $${pair##*:} --out runs/ablation-$$name "$$@" || exit 1; \
		done; \
		$(BIN)/agcnn evaluate --data $(DATA) --phase val --no-baselines --threads 1 --models runs/ablation-$$name \
			--json results/ablation_heading_deterministic_$${name}_val.json || exit 1; \
	done

designs: setup     ## refit the heading models' sampling designs on their training splits (network frozen), in place
	$(BIN)/agcnn fit-design --data $(DATA) --in-place --json results/sample_design.json \
		src/agcnn/pretrained/*-heading-probabilistic.pt $(SEED_MODELS)/seed*/*-heading-probabilistic.pt
	$(BIN)/agcnn fit-design --data $(DATA) --in-place --json results/sample_design_stgcnn.json \
		src/agcnn/pretrained/*-heading-stgcnn-probabilistic.pt $(SEED_MODELS)/seed*/*-heading-stgcnn-probabilistic.pt

tails: setup       ## refit the heavy position tail of the heading models on their training splits, in place
	$(BIN)/agcnn fit-tail --data $(DATA) --in-place --json results/position_tail.json \
		src/agcnn/pretrained/*-heading-probabilistic.pt src/agcnn/pretrained/*-heading-stgcnn-probabilistic.pt \
		$(SEED_MODELS)/seed*/*-heading-probabilistic.pt $(SEED_MODELS)/seed*/*-heading-stgcnn-probabilistic.pt

table: setup       ## Table 1 with every shipped model → results/eth_ucy.json (QMC → eth_ucy_qmc.json; velocity_window.json; validation → eth_ucy_val.json)
	$(BIN)/agcnn evaluate --data $(DATA) --anchors $(ANCHORS) --json results/eth_ucy.json
	$(BIN)/agcnn evaluate --data $(DATA) --anchors $(ANCHORS) --sampler qmc --json results/eth_ucy_qmc.json
	for seed in 1 2; do $(BIN)/agcnn evaluate --data $(DATA) --models $(SEED_MODELS)/seed$$seed --no-baselines \
		--json results/eth_ucy_seed$$seed.json || exit 1; done
	$(BIN)/agcnn experiment velocity-window --data $(DATA) --json results/velocity_window.json
	$(BIN)/agcnn evaluate --data $(DATA) --phase val --no-baselines --json results/eth_ucy_val.json

# the two scaling runs come one after the other, each in a fresh process (an allocator's state carries over)
benchmark: setup   ## latency / throughput of the deployment path → results/benchmark.json; large crowds → benchmark_scaling{,_malloc}.json, sparse_graph.json; training arithmetic → training_arithmetic.json
	$(BIN)/agcnn benchmark --data $(DATA) --json results/benchmark.json
	$(BIN)/agcnn benchmark --data $(DATA) --training results/training_arithmetic.json
	$(BIN)/agcnn benchmark --data $(DATA) --sparse-accuracy results/sparse_graph_train.json --sparse-phase train
	$(BIN)/agcnn benchmark --data $(DATA) --sparse-accuracy results/sparse_graph.json
	$(BIN)/agcnn benchmark --data $(DATA) --scaling results/benchmark_scaling.json
	MALLOC_MMAP_THRESHOLD_=268435456 MALLOC_TRIM_THRESHOLD_=536870912 \
		$(BIN)/agcnn benchmark --data $(DATA) --scaling results/benchmark_scaling_malloc.json

on-vehicle: setup  ## the paper's on-vehicle setting from CITR (and ETH/UCY) → results/on_vehicle*.{json,png}
	$(BIN)/agcnn vehicle-view --citr $(CITR) --eth-ucy $(DATA)/raw/all_data --out data/onvehicle
	$(BIN)/agcnn experiment on-vehicle --data data/onvehicle --json results/on_vehicle.json
	for seed in 1 2; do $(BIN)/agcnn experiment on-vehicle --data data/onvehicle --seed $$seed \
		--out runs/on-vehicle-seed$$seed --json results/on_vehicle_seed$$seed.json || exit 1; done
	$(BIN)/agcnn experiment on-vehicle --data data/onvehicle --dataset eth_ucy --out runs/on-vehicle-eth-ucy \
		--json results/on_vehicle_eth_ucy.json

on-vehicle-cross: setup  ## on-vehicle models trained on CITR, ETH/UCY and both, each tested on both; ships the all-data models
	$(BIN)/agcnn vehicle-view --citr $(CITR) --eth-ucy $(DATA)/raw/all_data --out data/onvehicle
	$(BIN)/agcnn experiment on-vehicle-cross --data data/onvehicle --datasets citr eth_ucy $(EXTRA_ONVEHICLE) \
		--epochs 30 --out runs/on-vehicle-cross --json results/on_vehicle_cross.json --ship

labelling: setup   ## simulated CITR logs → shipped pedestrian classifier → results/labelling.json (README "Automatic labelling")
	for phase in train val test; do $(BIN)/agcnn simulate-log --citr $(CITR) --phase $$phase \
		--out data/labelling/$$phase --force || exit 1; done
	$(BIN)/agcnn label train-classifier data/labelling/train --out runs/labelling/classifier.pt --ship --force
	$(BIN)/agcnn experiment labelling --data data/labelling --out runs/labelling --epochs 100 --json results/labelling.json

labelling-images: setup   ## simulated CITR logs with camera images → 3D vs 3D + 2D classifier → results/labelling_image_branch.json
	for phase in train test; do $(BIN)/agcnn simulate-log --citr $(CITR) --phase $$phase --seconds 6 --images \
		--out data/labelling-images/$$phase --force || exit 1; done
	OMP_NUM_THREADS=1 $(BIN)/agcnn label evaluate-image-branch data/labelling-images --out runs/labelling-images \
		--epochs 10 --json results/labelling_image_branch.json --readme README.md --force

report: setup      ## regenerate the README tables from results/*.json
	$(BIN)/agcnn report
