# The README's two commands: `make run` and `make test`. Each makes .venv if needed.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
OUT    ?= out

.PHONY: run test freq bench clean

# system packages (libportaudio2, jackd2, libsndfile1; apt-get, with sudo when not root)
$(VENV)/.system-deps: tools/install-system-deps.sh
	bash tools/install-system-deps.sh
	mkdir -p $(VENV) && touch $@

$(BIN)/.installed-run: pyproject.toml $(VENV)/.system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[plot,jack]'
	touch $@

$(BIN)/.installed-test: pyproject.toml $(VENV)/.system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[plot,test]'
	touch $@ $(BIN)/.installed-run

run: $(BIN)/.installed-run
	$(BIN)/bpc-rt identify --out $(OUT)/paths.npz --report $(OUT)/identify.json
	$(BIN)/bpc-rt control --paths $(OUT)/paths.npz --report $(OUT)/control.json

freq: $(BIN)/.installed-run
	$(BIN)/bpc-rt simulate freq --config configs/paper-sim.yaml --out $(OUT)/freq

# the tests that stream against the wall clock (-m realtime) run alone; the rest on
# two workers
test: $(BIN)/.installed-test
	$(BIN)/python -m pytest -q -n 2 -m "not realtime" --durations=10
	$(BIN)/python -m pytest -q -m realtime --durations=10

bench: $(BIN)/.installed-test
	$(BIN)/python tools/bench_kernel.py --json $(OUT)/bench_kernel.json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
