# nli-coach: everything a fresh machine needs is installed by these targets.
#   make demo   - the main job end to end on the embedded defaults; report in reports/demo/
#   make test   - ruff check and ruff format --check (pyproject.toml [tool.ruff]), then the whole test suite (unit + integration)
#   make bench  - every benchmark in benchmarks/ in turn (benchmarks/run_all.py; --list, --only NAME)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: install sysdeps demo test test-fast bench clean

# Debian packages the tests need: espeak-ng (TTS for synthetic coach audio), sox, PortAudio (sounddevice),
# Chromium + driver (the annotation app's browser test). Skipped when already present; when some are
# missing and cannot be installed (no root, no network), this fails and says what to install: the tests
# would otherwise fail on a half-installed machine.
sysdeps:
	@missing=""; \
	command -v espeak-ng >/dev/null || missing="$$missing espeak-ng"; \
	command -v sox >/dev/null || missing="$$missing sox"; \
	{ ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } | grep -q libportaudio || missing="$$missing libportaudio2"; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	command -v chromedriver >/dev/null || missing="$$missing chromium-driver"; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; }; then \
	    echo "ERROR: Debian packages missing:$$missing (apt-get could not install them: it needs root and a network)." >&2; \
	    echo "The tests need them. Install them, then run make again:" >&2; \
	    echo "    sudo apt-get update && sudo apt-get install -y$$missing" >&2; \
	    exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and explicitly: an unpinned resolve pulls a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	# every part's extra + the test tools (pyproject.toml: core = the classifier; corpus, annotate, rl, ray)
	$(BIN)/pip install -q -e '.[all,dev]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

install: sysdeps $(STAMP)

demo: install
	$(BIN)/python -m nli_coach.demo --out reports/demo

test: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q tests

test-fast: install
	$(BIN)/python -m pytest -q tests -m "not integration and not browser"

bench: install
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf reports runs .pytest_cache
