# The two commands of the README: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch first, on its own: pip then takes the wheel that fits this platform (override for CUDA etc.).
TORCH_SPEC ?= "torch>=2.4" "torchvision>=0.19"

.PHONY: venv demo test test-all lint docs bench release-check clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch, torchvision" 2>/dev/null || $(BIN)/python -m pip install $(TORCH_SPEC)
	$(BIN)/python -m pip install -e ".[dev]"
	touch $@

venv: $(BIN)/.installed

demo: venv
	$(BIN)/convitac demo

test: venv
	$(BIN)/python -m pytest -q -n auto

test-all: venv
	$(BIN)/python -m pytest -q -n auto -m ""

lint: venv
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/mypy src

docs: venv
	$(BIN)/python -m convitac.cli.reference docs/reference/cli.md
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

bench: venv
	$(BIN)/python benchmarks/bench_synthetic.py
	$(BIN)/python benchmarks/bench_attention.py
	$(BIN)/python benchmarks/bench_precision.py

# sdist + wheel, the wheel installed in a fresh venv and run from outside the clone
release-check: venv
	scripts/release_check.sh $(BIN)/python $(PYTHON) $(TORCH_SPEC)

clean:
	rm -rf $(VENV) runs site .pytest_cache dist dist.log .release-check-venv
