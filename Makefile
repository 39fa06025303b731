# Set-up and everyday commands. Everything installs into .venv with the pinned constraints.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-fast lint format bench docs clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev,distributed,docs]'
	touch $@

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/cdrloa demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)  # skips the tests marked slow (over ~4 s each)
	$(BIN)/python -m pytest -q -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

docs: $(STAMP)  # the documentation site, into build/site; warnings are errors
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_plant.py

clean:
	rm -rf build .pytest_cache .ruff_cache

# Cross compiler, newlib and QEMU for the embedded tests (tests/test_embedded.py, export/):
# installs the Debian packages when a tool is missing, else does nothing. Needs root (CI is root).
EMBEDDED_PACKAGES := gcc-arm-none-eabi libnewlib-arm-none-eabi libnewlib-dev qemu-system-arm
.PHONY: embedded-toolchain
embedded-toolchain:
	@if command -v arm-none-eabi-gcc >/dev/null 2>&1 && command -v qemu-system-arm >/dev/null 2>&1 \
	    && [ -f "$$(arm-none-eabi-gcc -print-file-name=nano.specs)" ]; then \
	    echo "embedded-toolchain: arm-none-eabi-gcc, newlib and qemu-system-arm are installed"; \
	else \
	    if [ "$$(id -u)" != 0 ]; then \
	        echo "embedded-toolchain: installing $(EMBEDDED_PACKAGES) needs root (sudo make $@)" >&2; \
	        exit 1; \
	    fi; \
	    echo "embedded-toolchain: apt-get update && apt-get install $(EMBEDDED_PACKAGES)"; \
	    apt-get update && DEBIAN_FRONTEND=noninteractive \
	        apt-get install -y --no-install-recommends $(EMBEDDED_PACKAGES); \
	fi
