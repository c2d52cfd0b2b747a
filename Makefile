# The two set-up commands of the README: `make demo` runs the main job,
# `make test` runs the test suite. Both install missing system packages first.
# `make test-references` runs the comparisons with PyTorch, OpenCV and JAAD.

.PHONY: setup demo test lint test-references reference-fixtures run-references

SHELL := /bin/bash

setup:
	./scripts/setup-system.sh

# The main job on the embedded clip: forecasts.csv and rendered frames in demo_out/.
demo: setup
	cargo run --release -- demo

test: setup
	cargo test --all-targets

lint: setup
	cargo fmt --check
	cargo clippy --all-targets -- -D warnings

# ---------------------------------------------------------------------------
# Reference tests: a virtualenv with the generators' packages (from PyPI),
# every fixture written by tools/*_reference.py, a check that each file the
# tests read is there, then those tests with DTP_REQUIRE_REFERENCES=1, so a
# missing fixture fails instead of skipping. `make test` builds with the test
# profile, which this reuses; locally `make test-references CARGO_TEST="cargo
# test --release"` reuses a release build instead.
# `make reference-fixtures` only writes the fixtures and `make run-references`
# only runs the tests on them: CI does the first before the Rust build, then
# deletes the virtualenv (torch from PyPI brings about 6 GB of CUDA libraries)
# so that the disk holds the build.
CARGO_TEST ?= cargo test
VENV := .venv-references
PY := $(VENV)/bin/python
VTEST := /usr/share/doc/opencv-doc/examples/data/vtest.avi
JAAD := ../shared/data/jaad/annotations

RESNET18 := $(addprefix tools/out/resnet18/,input.safetensors expected.safetensors \
	expected_f16.safetensors weights.safetensors weights_f16.safetensors \
	weights_module_prefix.safetensors weights_module_prefix_f16.safetensors)
YOLOV3 := $(addprefix tools/out/yolov3/,yolov3.weights state.safetensors \
	input.safetensors expected.safetensors)
TRAIN := $(addprefix tools/out/train/,init.safetensors batch.safetensors meta.json \
	$(foreach bn,partial train,expected_$(bn)_1.safetensors expected_$(bn)_3.safetensors))
FPL := $(foreach c,all loc,$(addprefix tools/out/fpl/$(c)/,init.safetensors batch.safetensors meta.json \
	$(foreach p,f64 f32,eval_$(p).safetensors steps1_$(p).safetensors steps3_$(p).safetensors grads_$(p).safetensors)))
FLOWNET := tools/out/flownet2css/weights.safetensors $(foreach s,128x192 192x256 120x200,\
	tools/out/flownet2css/$(s)/input.safetensors tools/out/flownet2css/$(s)/expected.safetensors)
OPENCV := $(addprefix tools/out/opencv/,hog_frame1.safetensors hog_det.txt \
	$(foreach f,000001 000002 000003 000050 000051,frames/$(f).png) \
	gray_000001.png gray_000050.png \
	farneback_000001_000002.flo farneback_000050_000051.flo)
FASTERRCNN := tools/out/fasterrcnn/weights.safetensors $(foreach s,240x320 237x311,\
	tools/out/fasterrcnn/$(s)/input.safetensors tools/out/fasterrcnn/$(s)/expected.safetensors)
KEYPOINTRCNN := tools/out/keypointrcnn/weights.safetensors $(foreach s,240x320 237x311,\
	$(addprefix tools/out/keypointrcnn/$(s)/,input.safetensors input_boxes.safetensors expected.safetensors))
DETECTION_OPS := $(addprefix tools/out/detection_ops/,anchors.safetensors decode.safetensors \
	remove_small.safetensors nms.safetensors roi_align.safetensors multiscale.safetensors)
PTH := $(addprefix tools/out/pth/,$(foreach m,resnet18 dtp flownet2css fasterrcnn dtypes,$(m)_zip.pth $(m)_legacy.pth) \
	resnet18.safetensors dtp.safetensors dtypes.safetensors \
	$(foreach m,resnet18 dtp flownet2css fasterrcnn,$(m)_input.safetensors) \
	refuse_os_system_zip.pth refuse_os_system_legacy.pth refuse_eval.pth refuse_short_storage.pth \
	refuse_huge_size.pth refuse_huge_view.pth refuse_zip_bomb.pth refuse_no_tensors_zip.pth \
	refuse_no_tensors_legacy.pth)
REFERENCE_FIXTURES := $(RESNET18) $(YOLOV3) $(TRAIN) $(FPL) $(FLOWNET) $(OPENCV) $(FASTERRCNN) $(KEYPOINTRCNN) $(DETECTION_OPS) $(PTH) $(VTEST)

# BINARY or BINARY:FILTER (the binary's tests whose names contain FILTER).
# For pth only the parity test runs again: it requires every fixture its
# binary reads, which `make test` then found too, so its slow `dtp infer`
# tests (3 minutes in the test profile) are not run twice.
REFERENCE_TESTS := pth:every_checkpoint_reads_as_its_safetensors resnet18_pytorch yolov3_pytorch train_pytorch fpl_pytorch flownet2css_pytorch fasterrcnn_pytorch keypointrcnn_pytorch pose \
	detection_ops_torchvision farneback:flow_matches_opencv hog:match_opencv video:same_pixels_as_the_ffmpeg_command_line
# The JAAD annotations cannot be made: they come with the workplace's
# ../shared/data, outside the repository. Where that folder is absent their
# tests are skipped with a line saying so; every generated fixture is required.
JAAD_TESTS := jaad:real_training_annotations jaad_tracking

$(VENV)/installed:
	./scripts/setup-system.sh python3-venv
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check --no-cache-dir \
		torch torchvision safetensors numpy "opencv-python-headless<5"
	touch $@

$(VTEST):
	./scripts/setup-system.sh opencv-doc

# One generator per group; make reruns it when its script changes.
$(RESNET18) &: tools/resnet18_reference.py $(VENV)/installed
	$(PY) $<
$(YOLOV3) &: tools/yolov3_reference.py models/yolov3.cfg $(VENV)/installed
	$(PY) $<
$(TRAIN) &: tools/train_reference.py $(VENV)/installed
	$(PY) $<
$(FPL) &: tools/fpl_reference.py $(VENV)/installed
	$(PY) $<
$(FLOWNET) &: tools/flownet2css_reference.py $(VENV)/installed
	$(PY) $<
$(FASTERRCNN) &: tools/fasterrcnn_reference.py $(VENV)/installed
	$(PY) $<
$(KEYPOINTRCNN) &: tools/keypointrcnn_reference.py $(VENV)/installed
	$(PY) $<
$(DETECTION_OPS) &: tools/detection_ops_reference.py $(VENV)/installed
	$(PY) $<
# Its FlowNet2-CSS and Faster R-CNN checkpoints hold those fixtures' weights.
$(PTH) &: tools/pth_reference.py tools/out/flownet2css/weights.safetensors \
		tools/out/fasterrcnn/weights.safetensors $(VENV)/installed
	$(PY) $<
$(OPENCV) &: tools/opencv_reference.py $(VTEST) $(VENV)/installed
	$(PY) $<

reference-fixtures: setup $(RESNET18) $(YOLOV3) $(TRAIN) $(FPL) $(FLOWNET) $(OPENCV) $(FASTERRCNN) $(KEYPOINTRCNN) $(DETECTION_OPS) $(PTH)

test-references: reference-fixtures
	$(MAKE) run-references

run-references: setup
	@for f in $(REFERENCE_FIXTURES); do \
		[ -e "$$f" ] || { echo "missing reference fixture: $$f (make reference-fixtures writes it)" >&2; exit 1; }; \
	done
	@set -eo pipefail; log=target/test-references.log; mkdir -p target; \
	tests="$(REFERENCE_TESTS)"; \
	if [ -d $(JAAD) ]; then tests="$$tests $(JAAD_TESTS)"; \
	else echo "SKIPPED: no JAAD annotations at $(JAAD): $(JAAD_TESTS) did not run"; fi; \
	for t in $$tests; do \
		bin=$${t%%:*}; filter=$${t#$$bin}; filter=$${filter#:}; \
		echo "== reference tests: $$bin $$filter"; \
		DTP_REQUIRE_REFERENCES=1 $(CARGO_TEST) --test $$bin -- $$filter 2>&1 | tee $$log; \
		grep -q '^running [1-9]' $$log || { echo "$$t: no test ran" >&2; exit 1; }; \
	done
