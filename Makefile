# Thin index of scripts/ (README.md: the two commands are `make demo` and `make test`).
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1
export MKL_NUM_THREADS := 1

.PHONY: demo test lint install clean

$(STAMP): pyproject.toml
	scripts/install.sh "$(PY)"
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	scripts/demo.sh

test: $(STAMP)
	scripts/test.sh

lint: $(STAMP)
	scripts/lint.sh

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
