# The README's two commands (`make demo`, `make test`) and the few the developers use.
# Each target first makes sure .venv matches requirements.lock + pyproject.toml (`make test` and
# `make templates` also the older Blenders' venvs).

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
LOCK_HASH := $(shell cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)
VENV_STAMP := $(VENV)/.roadsign-$(LOCK_HASH)

# The older Blender LTS releases the extension supports (blender_manifest.toml's
# blender_version_min and the next LTS): the tests marked blender_versions also run on each, in
# a venv of its own, .venv-bpy<major.minor>, holding requirements.lock with this bpy instead.
OLD_BPYS := 4.2.23 4.5.18
old_venv = .venv-bpy$(basename $(1))# 4.2.23 -> .venv-bpy4.2
old_stamp = $(call old_venv,$(1))/.roadsign-$(LOCK_HASH)-bpy$(1)
OLD_STAMPS := $(foreach v,$(OLD_BPYS),$(call old_stamp,$(v)))

.PHONY: venv old-venvs test demo extension templates lock clean

venv: $(VENV_STAMP)

old-venvs: $(OLD_STAMPS)

$(VENV_STAMP): requirements.lock pyproject.toml
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet -r requirements.lock
	$(VENV)/bin/pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

# $(1): a bpy version of OLD_BPYS
define old_venv_rule
$(call old_stamp,$(1)): requirements.lock pyproject.toml
	rm -rf $(call old_venv,$(1))
	$(PYTHON) -m venv $(call old_venv,$(1))
	{ grep -v '^bpy==' requirements.lock; echo bpy==$(1); } > $(call old_venv,$(1))/requirements.txt
	$(call old_venv,$(1))/bin/pip install --quiet -r $(call old_venv,$(1))/requirements.txt
	$(call old_venv,$(1))/bin/pip install --quiet --no-deps --no-build-isolation -e .
	touch $$@
endef
$(foreach v,$(OLD_BPYS),$(eval $(call old_venv_rule,$(v))))

# The ci scene is rendered by this venv's Blender before any test runs, so the older Blenders'
# tests take it from the cache (its key does not depend on the Blender version) and never
# render a scene of their own into it.
test: $(VENV_STAMP) $(OLD_STAMPS)
	$(PY) -c "from training.synth_city.scene import synth_scene; synth_scene('ci', 0)"
	$(PY) -m pytest -q
	failed=0; for py in $(foreach v,$(OLD_BPYS),$(call old_venv,$(v))/bin/python); do \
		$$py -c 'import bpy; print("bpy", bpy.app.version_string)' && $$py -m pytest -q -m blender_versions || failed=1; \
	done; exit $$failed

demo: $(VENV_STAMP)
	$(PY) -m roadsign_addon.cli demo --out demo

# The installable extension zips (one per platform) in dist/.
extension: $(VENV_STAMP)
	$(PY) -m roadsign_addon.blender.extension_build --out dist

# Regenerate templates.blend from its script (deterministic; the result is committed), with the
# oldest Blender the extension supports: Blender 4.2 cannot open a .blend that 5.0 saved.
OLDEST_BPY := $(firstword $(OLD_BPYS))
templates: $(call old_stamp,$(OLDEST_BPY))
	$(call old_venv,$(OLDEST_BPY))/bin/python -m roadsign_addon.blender.build_templates --out templates.blend

# Re-pin: resolve the loose requirements again and write the lock file.
lock:
	rm -rf /tmp/roadsign-lock-venv
	$(PYTHON) -m venv /tmp/roadsign-lock-venv
	/tmp/roadsign-lock-venv/bin/pip install --quiet bpy==5.0.1 opencv-contrib-python-headless==4.11.0.86 \
		scipy pyproj torch==2.14.1 torchvision==0.29.1 pycocotools tqdm pytest ray==2.61.0
	{ echo "# Exact versions known to work together (Python 3.11, linux x86-64). Regenerate with \`make lock\`."; \
	  /tmp/roadsign-lock-venv/bin/pip freeze; } > requirements.lock

clean:
	rm -rf $(VENV) $(foreach v,$(OLD_BPYS),$(call old_venv,$(v))) build dist demo .pytest_cache
