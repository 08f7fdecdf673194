# One-command entry points. Each target sets up .venv first (CPU PyTorch, pinned in constraints.txt).
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
DATA   ?= $(if $(AGCNN_DATA),$(AGCNN_DATA),../shared/datasets/eth_ucy)
ANCHORS ?= $(abspath $(DATA)/../../anchors/social-stgcnn)

.PHONY: setup demo test table train-all benchmark

$(BIN)/agcnn: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e ".[test]"
	touch $@

setup: $(BIN)/agcnn

demo: setup          ## the main job: forecast the built-in demo scene with the shipped model
	$(BIN)/agcnn predict --model zara1-probabilistic --out results/demo

test: setup          ## the test suite (needs the ETH/UCY data at $(DATA))
	AGCNN_DATA=$(DATA) $(BIN)/python -m pytest -q

table: setup         ## Table 1: every method, five splits, results/eth_ucy.json
	$(BIN)/agcnn evaluate --data $(DATA) --anchors $(ANCHORS) --json results/eth_ucy.json

train-all: setup     ## retrain every shipped model (about 2-4 min per model on 2 cores)
	$(BIN)/agcnn train --data $(DATA) --splits all --head probabilistic --ship
	$(BIN)/agcnn train --data $(DATA) --splits all --head deterministic --ship
