# nli-coach: everything a fresh machine needs is installed by these targets.
#   make demo   - the main job end to end on the embedded defaults; report in reports/demo/
#   make test   - the whole test suite (unit + integration)
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: install sysdeps demo test test-fast bench clean

# Debian packages: espeak-ng (TTS for synthetic coach audio), sox, PortAudio (sounddevice),
# Chromium + driver (the annotation app's browser test). Skipped when already present.
sysdeps:
	@if ! command -v espeak-ng >/dev/null || ! command -v chromium >/dev/null || ! ldconfig -p | grep -q libportaudio; then \
	  echo "installing Debian packages (espeak-ng sox libportaudio2 chromium chromium-driver)"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq espeak-ng sox libportaudio2 chromium chromium-driver >/dev/null) \
	    || echo "WARNING: could not install Debian packages; TTS/browser tests will be skipped"; \
	fi

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first and explicitly: an unpinned resolve pulls a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

install: sysdeps $(STAMP)

demo: install
	$(BIN)/python -m nli_taxonomy.demo --out reports/demo

test: install
	$(BIN)/python -m pytest -q tests

test-fast: install
	$(BIN)/python -m pytest -q tests -m "not integration and not browser"

bench: install
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf reports runs .pytest_cache
