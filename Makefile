# hairgi: the two commands a new machine needs are `make demo` and `make test`.
# Both create .venv, install the pinned requirements and build the extension.

PYTHON ?= python3
VENV   := .venv
# Blender's bpy (examples/render_cycles.py): its own venv, it needs numpy < 2 and Python 3.11.
BLENDER_VENV := .venv-blender
PY     := $(VENV)/bin/python
OUT    := out

.PHONY: demo test build venv blender rust-test py-test bench fuzz-bench scale-bench clean

$(VENV)/.installed: requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -r requirements.txt
	touch $@

venv: $(VENV)/.installed

$(BLENDER_VENV)/.installed: requirements-blender.txt
	$(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/pip install --quiet --upgrade pip
	$(BLENDER_VENV)/bin/pip install --quiet -r requirements-blender.txt
	touch $@

blender: $(BLENDER_VENV)/.installed

build: venv
	VIRTUAL_ENV=$(abspath $(VENV)) PATH=$(abspath $(VENV))/bin:$$PATH \
	  $(VENV)/bin/maturin develop --quiet --release -m usd_bridge/Cargo.toml

# The main job on the bundled example scene.
demo: build
	mkdir -p $(OUT)
	$(PY) examples/make_groom.py $(OUT)/groom.usdc
	$(VENV)/bin/hairgi bake $(OUT)/groom.usdc --out $(OUT)/groom_gi.usdc --report $(OUT)/groom_gi.report.json
	@echo "result: $(abspath $(OUT))/groom_gi.usdc (open it with usdview; it sublayers the scene)"
	@echo "report: $(abspath $(OUT))/groom_gi.report.json"

# Every test: the Rust core's unit and integration tests, then the scene tests.
test: build rust-test py-test

rust-test:
	cargo test --release -p hairgi -p hairgi_bridge

py-test: build blender
	$(PY) -m pytest -q tests usd_bridge/tests

bench: build
	cargo bench -p hairgi

# The mutation fuzzer's bench: 5,000 mutants (docs/fuzz.md); make test runs a fixed 240.
fuzz-bench: build
	mkdir -p $(OUT)
	$(PY) tests/fuzz_usd.py run --count 5000 --jobs 2 --json $(OUT)/fuzz.json

# The scale bench (docs/scale.md): production-size grooms, --no-gi, seconds and memory per
# stage and their growth; a few minutes on 2 cores, not part of `make test`. GI rows:
#   $(PY) benches/scale.py --gi 7500x100,15000x100,30000x100 --md docs/scale.md
scale-bench: build
	mkdir -p $(OUT)
	$(PY) benches/scale.py --work $(OUT)/scale --trace 30000x400 --md docs/scale.md

clean:
	rm -rf $(VENV) $(BLENDER_VENV) $(OUT) target
