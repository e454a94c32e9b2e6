# airexo-adapt: the user-facing commands. Everything real lives behind `python -m pipeline` and friends.
PY := .venv/bin/python
SAMPLE_DIR ?= data/sample
DATASET ?= $(SAMPLE_DIR)
DATASET_NAME = $(notdir $(patsubst %/,%,$(DATASET)))
OUT ?= outputs/$(DATASET_NAME)
WORKERS ?=
ARGS ?=

.PHONY: setup adapt sample test bench push fidelity calibrate compare eval-policy compare-policies tiny-sd \
  train-controlnet bench-refine lint clean

setup:  ## system packages (as root, when missing), .venv/, project + RISE-2 plugin editable
	@bash scripts/setup.sh

SAMPLE_OUT = $(if $(filter outputs/$(DATASET_NAME),$(OUT)),$(SAMPLE_DIR),$(OUT))
CALIBRATION ?=

# The sample: recordings + ground truth, then its calibration session (board, zero pose, play),
# then the robot play dataset in <sample>/play (ControlNet refiner training; not read by `make adapt`).
$(SAMPLE_DIR)/dataset.yaml:
	$(PY) -m sample --out $(SAMPLE_DIR)
	$(PY) -m calibrate.sample_session $(SAMPLE_DIR)
	$(PY) -m sample.play --out $(SAMPLE_DIR)/play

sample:  ## write the embedded sample (+ ground_truth/, calibration session, play/) to OUT (default data/sample)
	$(PY) -m sample --out $(SAMPLE_OUT) $(ARGS)
	$(PY) -m calibrate.sample_session $(SAMPLE_OUT)
	$(PY) -m sample.play --out $(SAMPLE_OUT)/play $(filter --short,$(ARGS))

# The learned refiner: make adapt CONTROLNET=<controlnet folder> BASE=<SD 1.5 folder> (else dataset.yaml decides).
BASE ?=
CONTROLNET ?=
REFINE_ARGS = $(if $(CONTROLNET),--visual-set refine=controlnet --visual-set controlnet.controlnet=$(CONTROLNET) \
  --visual-set controlnet.base_model=$(BASE))

adapt: $(if $(filter $(SAMPLE_DIR),$(DATASET)),$(SAMPLE_DIR)/dataset.yaml)  ## convert DATASET (default: the sample) into OUT
	$(PY) -m pipeline adapt $(DATASET) $(OUT) --overwrite $(if $(WORKERS),--workers $(WORKERS)) \
	  $(if $(CALIBRATION),--calibration $(CALIBRATION)) $(REFINE_ARGS) $(ARGS)

test:  ## the test suite
	$(PY) -m pytest $(ARGS)

bench: $(SAMPLE_DIR)/dataset.yaml  ## pipeline throughput/floor/memory -> outputs/bench.json; RISE-2 speed/memory on OUT -> outputs/bench_rise2.json
	$(PY) -m pipeline bench $(DATASET) $(ARGS)
	@test -f $(OUT)/meta/info.json || { echo "bench: no converted dataset at $(OUT) for the RISE-2 benchmark; converting it (make adapt)"; \
	  $(MAKE) --no-print-directory adapt ARGS=; }
	$(PY) -m lerobot_policy_rise2.bench --dataset-root $(OUT) --json outputs/bench_rise2.json $(RISE2_ARGS)

push:  ## upload a converted dataset: make push DATASET_DIR=outputs/sample REPO=user/name
	$(PY) -m pipeline push $(DATASET_DIR) $(REPO) $(ARGS)

# `make fidelity`: the default and the hard sample (generated when missing); DATASET= or OUT= given: that one
# dataset. python -m fidelity.suite converts a scene first when OUT/meta/info.json is missing.
HARD_DIR ?= data/sample_hard
FIDELITY_ONE = $(filter command line environment,$(origin DATASET) $(origin OUT))
FIDELITY_SCENES = $(if $(FIDELITY_ONE),--scene $(DATASET_NAME) $(DATASET) $(OUT),\
  --scene default $(SAMPLE_DIR) $(OUT) --scene hard $(HARD_DIR) outputs/$(notdir $(HARD_DIR)))

$(HARD_DIR)/dataset.yaml:
	$(PY) -m sample --hard --out $(HARD_DIR)

fidelity: $(if $(FIDELITY_ONE),$(if $(filter $(SAMPLE_DIR),$(DATASET)),$(SAMPLE_DIR)/dataset.yaml),\
  $(SAMPLE_DIR)/dataset.yaml $(HARD_DIR)/dataset.yaml)  ## adapted frames vs ground_truth/ (default + hard sample) -> outputs/fidelity.json
	$(PY) -m fidelity.suite $(FIDELITY_SCENES) $(if $(WORKERS),--workers $(WORKERS)) $(ARGS)

calibrate: $(if $(filter $(SAMPLE_DIR),$(DATASET)),$(SAMPLE_DIR)/dataset.yaml)  ## ArUco + differentiable-rendering calibration -> outputs/calibration/<name>/
	$(PY) -m calibrate $(DATASET) $(ARGS)
	@echo "use it: make adapt DATASET=$(DATASET) CALIBRATION=outputs/calibration/$(DATASET_NAME)/calibration.yaml"

compare:  ## make compare A=<dataset> B=<dataset> OUT=<folder>
	$(PY) -m compare $(A) $(B) --out $(OUT) $(ARGS)

eval-policy:  ## make eval-policy CKPT=<.../pretrained_model> DATASET=<converted dataset> -> eval.json next to CKPT
	$(PY) -m lerobot_policy_rise2.evaluate --checkpoint $(CKPT) --dataset-root $(if $(filter $(SAMPLE_DIR),$(DATASET)),$(OUT),$(DATASET)) $(ARGS)

compare-policies:  ## RISE-2 vs LeRobot's diffusion on the converted sample, same step budget (CPU, ~15 min)
	DATASET=$(if $(filter $(SAMPLE_DIR),$(DATASET)),outputs/sample,$(DATASET)) bash policies/rise2/scripts/compare_with_diffusion.sh $(ARGS)

PLAY ?= $(SAMPLE_DIR)/play
CN_OUT = $(if $(filter command line,$(origin OUT)),$(OUT),outputs/controlnet)

bench-refine:  ## diffusion refiner time/memory per frame (tiny models; ARGS=--full-size for SD 1.5's architecture)
	$(PY) -m controlnet bench $(ARGS)

tiny-sd:  ## a tiny RANDOM Stable-Diffusion-shaped base model for CPU demos -> outputs/tiny-sd
	$(PY) -m controlnet tiny-base outputs/tiny-sd

train-controlnet: $(if $(filter $(SAMPLE_DIR)/play,$(PLAY)),$(SAMPLE_DIR)/dataset.yaml)  ## make train-controlnet PLAY=<play dataset(s)> BASE=<SD 1.5 folder> OUT=<folder>
	@test -n "$(BASE)" || { echo "BASE=<local Stable Diffusion 1.5 folder> is required (make tiny-sd writes a" \
	  "tiny random one for CPU demos: BASE=outputs/tiny-sd)"; exit 2; }
	$(PY) -m controlnet train $(PLAY) --base $(BASE) --out $(CN_OUT) $(ARGS)

lint:
	.venv/bin/ruff check .

clean:
	rm -rf outputs data/sample data/sample_hard
