# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed

.PHONY: venv install web demo test bench clean

venv: $(PY)

$(PY):
	$(PYTHON) -m venv $(VENV)

# Re-install whenever the project or the pins change; pins live in constraints.txt only.
$(STAMP): $(PY) pyproject.toml constraints.txt
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c constraints.txt -e ".[train,test]"
	touch $(STAMP)

install: $(STAMP)

# The web viewer's runtime (onnxruntime-web, pinned by viewer/web/package-lock.json), which
# `nerf-view --web` copies into every site; without npm the web tests skip and say why.
WEB_STAMP := viewer/web/node_modules/.installed

$(WEB_STAMP): viewer/web/package.json viewer/web/package-lock.json
	@if command -v npm >/dev/null 2>&1; then \
	  cd viewer/web && npm ci --no-audit --no-fund --silent && touch node_modules/.installed; \
	else echo "make: npm not found: onnxruntime-web not installed (nerf-view --web needs it)" >&2; fi

web: $(WEB_STAMP)

demo: $(STAMP)
	$(PY) -m train demo --out demo_out

test: $(STAMP) $(WEB_STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) demo_out runs .pytest_cache viewer/web/node_modules
