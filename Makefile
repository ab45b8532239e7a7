# Two entry points, both idempotent: `make demo` (console on the simulator), `make test`.
VENV  := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test setup
demo: $(STAMP)
	$(VENV)/bin/stitch demo $(ARGS)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q $(ARGS)

setup: $(STAMP)

$(STAMP): pyproject.toml .ci/setup
	bash .ci/setup
	touch $(STAMP)
