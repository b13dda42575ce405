# Quick start: `make demo` runs the main job, `make test` runs the tests.
# Each target creates the virtualenv it needs (Python 3.11 + the package index only).
PYTHON ?= python3.11
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed

.PHONY: demo test bench clean chromium

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/powersvc demo

# POWERSVC_REQUIRE_BROWSER: the browser test fails, never skips, when Chromium or Playwright is missing
test: $(STAMP) chromium
	POWERSVC_REQUIRE_BROWSER=1 $(BIN)/python -m pytest -q

# The overlay's browser test (tests/overlay) and benchmark drive Debian's chromium through Playwright (never a
# browser download): installed from Debian's packages when missing, as root or with sudo.
CHROMIUM = /usr/bin/chromium
APT_CHROMIUM = apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
chromium:
	@if [ ! -x $(CHROMIUM) ]; then \
	  echo "installing Debian's chromium for the browser test"; \
	  if ! command -v apt-get >/dev/null; then \
	    echo "make: $(CHROMIUM) is missing and there is no apt-get: install Chromium at $(CHROMIUM) (the browser test fails in CI without it)" >&2; \
	  elif [ "$$(id -u)" = 0 ]; then sh -c '$(APT_CHROMIUM)'; \
	  elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then sudo sh -c '$(APT_CHROMIUM)'; \
	  else echo "make: $(CHROMIUM) is missing and neither root nor sudo can install it: run 'sudo apt-get install chromium' (the browser test fails in CI without it)" >&2; fi; \
	fi

bench: $(STAMP) chromium
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
