# mgncs: thin wrappers around scripts/ (all idempotent).
SHELL := /bin/bash
PY    := .venv/bin/python

.PHONY: setup test demo bench image clean distclean

setup:            ## create .venv, install pinned deps, build the interfaces, install the packages
	scripts/setup.sh

test:             ## set-up, ruff, every test (slow and ros included)
	scripts/test.sh

demo: setup       ## run the main job end to end
	scripts/demo.sh

image: setup      ## the node image for `mgncs run --containers` (starts a private Docker engine if none runs)
	@set -euo pipefail; source scripts/env.sh; export DOCKER_HOST="$$(scripts/docker-engine.sh start)"; \
	mgncs image; echo "use it with: export DOCKER_HOST=$$DOCKER_HOST"

bench: setup      ## run every bench/*.py with the venv python
	@set -euo pipefail; source scripts/env.sh; shopt -s nullglob; files=(bench/*.py); \
	if (( $${#files[@]} == 0 )); then echo "[bench] no bench/*.py"; exit 0; fi; \
	for f in "$${files[@]}"; do echo "[bench] == $$f"; python "$$f"; done

clean:            ## remove build products and caches (keeps .venv and out/; stops the private Docker engine)
	scripts/docker-engine.sh stop
	rm -rf build ros_ws/build ros_ws/install ros_ws/log .pytest_cache .ruff_cache
	find . -path ./.venv -prune -o -type d -name __pycache__ -exec rm -rf {} +

distclean: clean  ## also remove .venv (the next setup is a cold one)
	rm -rf .venv
