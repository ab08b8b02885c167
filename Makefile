# covrl: `make demo` trains and evaluates a planner on a local simulator; `make test` runs the suite.
# Both create a local virtual environment (.venv) with everything they need.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_STEPS ?= 100000
# PPO with the paper's settings is seed-sensitive this early: seed 2 learned by 100k steps here, a random seed may not.
DEMO_SEED ?= 2
DEMO_RUN := runs/demo-$(shell date +%Y%m%d-%H%M%S)

.PHONY: install demo test bench clean

install: $(VENV)/.installed

# torch is pinned in pyproject.toml (CPU build); an unpinned torch can pull a multi-GB CUDA build.
# setuptools notes that an editable install maps folders (covrl.trainer is ./trainer): covrl imports
# only names under covrl, so the note does not apply and is silenced.
# torch.compile (PPO's compiled update) needs a C++ compiler: installed here when apt-get can,
# else PPO runs SB3's own update (the same update, slower) and says so.
$(VENV)/.installed: pyproject.toml
	@command -v g++ >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 \
		&& apt-get install -y --no-install-recommends g++ >/dev/null; } \
		|| echo "note: no C++ compiler (apt-get install g++): PPO's update will run uncompiled"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip install --quiet -e '.[train,test]'
	touch $@

demo: install
	$(BIN)/covrl train --algo ppo --obstacles 0 --steps $(DEMO_STEPS) --seed $(DEMO_SEED) --out $(DEMO_RUN)
	$(BIN)/covrl eval --model $(DEMO_RUN)/model.zip --scenarios scenarios/open-100.jsonl

test: install
	$(BIN)/python -m pytest

bench: install
	$(BIN)/covrl bench all --out BENCHMARKS.md

# Build the image and run docker-compose.yml for real, plain and secure (needs root; installs Docker
# when missing; about 20 minutes on 2 cores, so not part of `make test`). See docs/deployment.md.
.PHONY: compose-test
compose-test:
	deploy/compose_test.sh

clean:
	rm -rf $(VENV) runs .pytest_cache
