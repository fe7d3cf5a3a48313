# The two set-up commands of the README. Both work on a fresh Debian machine as root.
PY ?= python3

.PHONY: deps demo test test-fast

# System libraries: open3d needs libusb-1.0-0; the browser tests need Debian's chromium.
deps:
	apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null

# Install and start the main job on the built-in demo.
demo: deps
	$(PY) -m pip install -q -e .
	corepp-viewer

# Install everything (with the test extras and chromium) and run the whole test suite, slow and browser tests included.
test: deps
	apt-get install -y -qq chromium >/dev/null
	$(PY) -m pip install -q -e '.[test]'
	$(PY) -m pytest -q

# The quick loop while developing: no slow or browser tests.
test-fast:
	$(PY) -m pytest -q -m "not slow and not browser"

# ---------------------------------------------------------------------------------------------------------
# How the shipped weights in corepp/assets/ (package data, so a wheel ships them) were made (fixed seeds; about 1 h on a 2-core CPU).
# Train data: 280 synthetic tubers (seed 11, 70/15/15 split); held-out test set: 51 tubers (seed 7).
RUNS ?= runs
THREADS ?= 2

.PHONY: weights evaluate-test
$(RUNS)/train/ground_truth.csv:
	corepp synth $(RUNS)/train --tubers 280 --seed 11 --frames-per-tuber 5 7 --workers 2
$(RUNS)/test51/ground_truth.csv:
	corepp synth $(RUNS)/test51 --tubers 51 --seed 7 --split test --frames-per-tuber 12 16 --workers 2

weights: $(RUNS)/train/ground_truth.csv
	corepp train-decoder --data $(RUNS)/train --out $(RUNS)/decoder --preset cpu --threads $(THREADS)
	corepp train-encoder --data $(RUNS)/train --arch corepp --decoder $(RUNS)/decoder/decoder \
		--latents $(RUNS)/decoder/train_latents --out $(RUNS)/enc_corepp --preset cpu --threads $(THREADS)
	corepp train-encoder --data $(RUNS)/train --arch core --decoder $(RUNS)/decoder/decoder \
		--latents $(RUNS)/decoder/train_latents --out $(RUNS)/enc_core --preset cpu --threads $(THREADS)
	corepp fit-baseline --data $(RUNS)/train --out corepp/assets/baseline.json
	cp $(RUNS)/decoder/decoder.safetensors $(RUNS)/decoder/decoder.json corepp/assets/
	cp $(RUNS)/enc_corepp/encoder_corepp.safetensors $(RUNS)/enc_corepp/encoder_corepp.json corepp/assets/
	cp $(RUNS)/enc_core/encoder_core.safetensors $(RUNS)/enc_core/encoder_core.json corepp/assets/

evaluate-test: $(RUNS)/test51/ground_truth.csv
	corepp evaluate --data $(RUNS)/test51 --split test --out $(RUNS)/results_test51 --chamfer-points 200000 --workers 2 --dtype auto
