# The two set-up commands of the README. Both work on a fresh Debian machine as root.
PY ?= python3

.PHONY: deps demo lint test test-fast

# System libraries: open3d needs libusb-1.0-0; the browser tests need Debian's chromium.
deps:
	apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null

# Install and start the main job on the built-in demo.
demo: deps
	$(PY) -m pip install -q -e .
	corepp-viewer

# Lint (ruff) and type-check (mypy) with the versions pinned in the `lint` extra; settings in pyproject.toml.
lint:
	$(PY) -m ruff check corepp corepp_viewer tests benchmarks
	$(PY) -m mypy

# Install everything (with the test extras and chromium), lint, and run the whole test suite, slow and browser
# tests included.
test: deps
	apt-get install -y -qq chromium >/dev/null
	$(PY) -m pip install -q -e '.[test]'
	$(MAKE) lint PY=$(PY)
	$(PY) -m pytest -q

# The quick loop while developing: no slow or browser tests.
test-fast:
	$(PY) -m pytest -q -m "not slow and not browser"

# ---------------------------------------------------------------------------------------------------------
# How the shipped weights were made (fixed seeds), and how to train on your own recordings:
#   make weights                               synthetic recordings with the real files' conventions, both
#                                              camera heights (2023 and 2025 set-ups) mixed
#   make weights DATA=/path/to/3DPotatoTwin    the real dataset (public layout), on the paper's split
#                                              (--split-file paper; NOT ground_truth.csv's `split` column, which
#                                              puts 33 of the paper's 51 test tubers into training), e.g. with
#                                              DEVICE=cuda on a GPU. A split.json at DATA's root wins, and so does
#                                              SPLIT_FILE=PATH; SPLIT_FILE= (empty) uses the dataset's own split.
# Every training stage resumes when rerun (RUNS holds data, checkpoints and logs); `corepp reconstruct` (the
# encoders' targets: the training tubers' latents re-optimised with the decoder frozen, from DeepSDF's zero
# start, so that tubers the decoder never saw get targets in the same chart, README "Training";
# about 30 min for 168 tubers on 2 AMX cores) starts over. WEIGHTS is where the finished weights are copied
# (default: corepp/assets, the package data a wheel ships).
RUNS ?= runs
THREADS ?= 2
DATA ?= $(RUNS)/train
DEVICE ?=
DECODER_PRESET ?= cpu
ENCODER_PRESET ?= cpu
# The shipped weights ran the cpu presets shortened to these epochs (milestones scaled with them), fine-tuned
# from the weights shipped before them: INIT_FROM=/tmp/prev/corepp/assets after
# `mkdir -p /tmp/prev && git archive 4417589 corepp/assets | tar -x -C /tmp/prev`; empty = the preset's own (cpu: 30 decoder
# and 14 encoder epochs).
DECODER_EPOCHS ?= 6
ENCODER_EPOCHS ?= 10
WEIGHTS ?= corepp/assets
# The split of DATA: synthetic recordings (ours: the `note` column says synthetic) and datasets with a split.json
# at the root use their own (empty SPLIT_FILE: split.json, else ground_truth.csv's split column); any other data
# is taken for the real dataset and gets the paper's split.
IS_SYNTHETIC = $(or $(filter $(RUNS)/train,$(DATA)),$(shell grep -qs ',synthetic' '$(DATA)/ground_truth.csv' && echo yes))
SPLIT_FILE ?= $(if $(or $(IS_SYNTHETIC),$(wildcard $(DATA)/split.json)),,paper)
SPLIT_FLAG = $(if $(SPLIT_FILE),--split-file $(SPLIT_FILE),)
# Fine-tuning start: a folder of weights in the assets layout (decoder, encoder_corepp, encoder_core) whose
# decoder and encoder features start the runs (train-decoder / train-encoder --init-from); empty = from scratch.
INIT_FROM ?=
DEC_INIT_FLAG = $(if $(INIT_FROM),--init-from $(INIT_FROM)/decoder,)
ENC_INIT_FLAG = $(if $(INIT_FROM),--init-from $(INIT_FROM)/encoder_$(1),)
DEVICE_FLAG = $(if $(DEVICE),--device $(DEVICE),)
# Perturbed copies of each training frame for the CoRe++ encoder (frame nuisances as augmentation, README
# "Training"; the shipped CoRe++ encoder: 3); 0 = none.
PERTURB_COPIES ?= 3
TRAIN = --threads $(THREADS) $(DEVICE_FLAG)
DEC_EPOCHS_FLAG = $(if $(DECODER_EPOCHS),--epochs $(DECODER_EPOCHS),)
ENC_EPOCHS_FLAG = $(if $(ENCODER_EPOCHS),--epochs $(ENCODER_EPOCHS),)

.PHONY: weights evaluate-test
$(RUNS)/train/ground_truth.csv:
	corepp synth $(RUNS)/train --tubers 240 --seed 19 --setup mixed --frames-per-tuber 4 6 \
		--cultivar-weights 0.45 0.35 0.2 --workers 2
$(RUNS)/test2023/ground_truth.csv:
	corepp synth $(RUNS)/test2023 --tubers 40 --seed 7 --setup 2023 --split test --frames-per-tuber 8 10 --workers 2
$(RUNS)/test2025/ground_truth.csv:
	corepp synth $(RUNS)/test2025 --tubers 40 --seed 7 --setup 2025 --split test --frames-per-tuber 8 10 --workers 2

weights: $(DATA)/ground_truth.csv
	corepp train-decoder --data $(DATA) $(SPLIT_FLAG) --out $(RUNS)/decoder --preset $(DECODER_PRESET) $(DEC_EPOCHS_FLAG) $(TRAIN) $(DEC_INIT_FLAG)
	corepp reconstruct --data $(DATA) $(SPLIT_FLAG) --split train --decoder $(RUNS)/decoder/decoder \
		--out $(RUNS)/decoder/targets --iterations 100 --samples-per-iter 4096 \
		--cache $(RUNS)/decoder/sdf_cache --threads $(THREADS)
	mkdir -p $(WEIGHTS)
	corepp fit-volume-head --decoder $(RUNS)/decoder/decoder --latents $(RUNS)/decoder/targets \
		--out $(WEIGHTS)/volume_head --threads $(THREADS)
	corepp train-encoder --data $(DATA) $(SPLIT_FLAG) --arch corepp --decoder $(RUNS)/decoder/decoder \
		--latents $(RUNS)/decoder/targets --out $(RUNS)/enc_corepp --preset $(ENCODER_PRESET) $(ENC_EPOCHS_FLAG) $(TRAIN) \
		--perturb-copies $(PERTURB_COPIES) $(call ENC_INIT_FLAG,corepp)
	corepp train-encoder --data $(DATA) $(SPLIT_FLAG) --arch core --decoder $(RUNS)/decoder/decoder \
		--latents $(RUNS)/decoder/targets --out $(RUNS)/enc_core --preset $(ENCODER_PRESET) $(ENC_EPOCHS_FLAG) $(TRAIN) \
		$(call ENC_INIT_FLAG,core)
	corepp fit-baseline --data $(DATA) $(SPLIT_FLAG) --out $(WEIGHTS)/baseline.json
	cp $(RUNS)/decoder/decoder.safetensors $(RUNS)/decoder/decoder.json $(WEIGHTS)/
	cp $(RUNS)/enc_corepp/encoder_corepp.safetensors $(RUNS)/enc_corepp/encoder_corepp.json $(WEIGHTS)/
	cp $(RUNS)/enc_core/encoder_core.safetensors $(RUNS)/enc_core/encoder_core.json $(WEIGHTS)/

# The held-out test sets (the same 40 tubers under each camera height) and their evaluation as reported.
evaluate-test: $(RUNS)/test2023/ground_truth.csv $(RUNS)/test2025/ground_truth.csv
	corepp evaluate --data $(RUNS)/test2023 --split test --out $(RUNS)/results_test2023 --chamfer-points 200000 --workers 2 --dtype auto
	corepp evaluate --data $(RUNS)/test2025 --split test --out $(RUNS)/results_test2025 --chamfer-points 200000 --workers 2 --dtype auto
