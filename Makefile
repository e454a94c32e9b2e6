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
	$(PY) -m tools.sample --out $(SAMPLE_DIR)
	$(PY) -m tools.sample.calibration_session $(SAMPLE_DIR)
	$(PY) -m tools.sample.play --out $(SAMPLE_DIR)/play

sample:  ## write the embedded sample (+ ground_truth/, calibration session, play/) to OUT (default data/sample)
	$(PY) -m tools.sample --out $(SAMPLE_OUT) $(ARGS)
	$(PY) -m tools.sample.calibration_session $(SAMPLE_OUT)
	$(PY) -m tools.sample.play --out $(SAMPLE_OUT)/play $(filter --short,$(ARGS))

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
# dataset. python -m tools.fidelity.suite converts a scene first when OUT/meta/info.json is missing.
HARD_DIR ?= data/sample_hard
FIDELITY_ONE = $(filter command line environment,$(origin DATASET) $(origin OUT))
FIDELITY_SCENES = $(if $(FIDELITY_ONE),--scene $(DATASET_NAME) $(DATASET) $(OUT),\
  --scene default $(SAMPLE_DIR) $(OUT) --scene hard $(HARD_DIR) outputs/$(notdir $(HARD_DIR)))

$(HARD_DIR)/dataset.yaml:
	$(PY) -m tools.sample --hard --out $(HARD_DIR)

fidelity: $(if $(FIDELITY_ONE),$(if $(filter $(SAMPLE_DIR),$(DATASET)),$(SAMPLE_DIR)/dataset.yaml),\
  $(SAMPLE_DIR)/dataset.yaml $(HARD_DIR)/dataset.yaml)  ## adapted frames vs ground_truth/ (default + hard sample) -> outputs/fidelity.json
	$(PY) -m tools.fidelity.suite $(FIDELITY_SCENES) $(if $(WORKERS),--workers $(WORKERS)) $(ARGS)

calibrate: $(if $(filter $(SAMPLE_DIR),$(DATASET)),$(SAMPLE_DIR)/dataset.yaml)  ## ArUco + differentiable-rendering calibration -> outputs/calibration/<name>/
	$(PY) -m calibrate $(DATASET) $(ARGS)
	@echo "use it: make adapt DATASET=$(DATASET) CALIBRATION=outputs/calibration/$(DATASET_NAME)/calibration.yaml"

compare:  ## make compare A=<dataset> B=<dataset> OUT=<folder>
	$(PY) -m tools.compare $(A) $(B) --out $(OUT) $(ARGS)

eval-policy:  ## make eval-policy CKPT=<.../pretrained_model> DATASET=<converted dataset> -> eval.json next to CKPT
	$(PY) -m lerobot_policy_rise2.evaluate --checkpoint $(CKPT) --dataset-root $(if $(filter $(SAMPLE_DIR),$(DATASET)),$(OUT),$(DATASET)) $(ARGS)

compare-policies:  ## RISE-2 vs LeRobot's diffusion on the converted sample, same step budget (CPU, ~15 min)
	DATASET=$(if $(filter $(SAMPLE_DIR),$(DATASET)),outputs/sample,$(DATASET)) bash policies/rise2/scripts/compare_with_diffusion.sh $(ARGS)

# LeRobot's own tools on a converted dataset (DATASET_DIR=<converted dataset>, default OUT = outputs/sample).
# ACT / diffusion cannot take the 1-channel depth video: they train on a colour + state copy (<dataset>_rgb,
# made with LeRobot's remove_feature and refreshed when the dataset is converted again).
.PHONY: lr-dataset rgb-only train-act train-diffusion viz
LR_DATASET = $(patsubst %/,%,$(if $(DATASET_DIR),$(DATASET_DIR),$(OUT)))
LR_NEEDS_ADAPT = $(if $(filter $(SAMPLE_DIR),$(DATASET)),$(if $(DATASET_DIR),,yes))
STEPS ?= 1000
EPISODE ?= 0
VIZ_OUT ?= outputs/viz

lr-dataset:
	@test -f $(LR_DATASET)/meta/info.json || { test -n "$(LR_NEEDS_ADAPT)" && \
	  echo "no converted dataset at $(LR_DATASET); converting the sample first (make adapt)" && \
	  $(MAKE) --no-print-directory adapt ARGS=; } || { echo "no LeRobot dataset at $(LR_DATASET)"; exit 2; }

rgb-only: lr-dataset  ## colour + state copy of a converted dataset -> <dataset>_rgb (DATASET_DIR=<dataset>)
	$(PY) -m pipeline.lerobot_tools rgb-only $(LR_DATASET) $(LR_DATASET)_rgb --overwrite

train-act: lr-dataset  ## LeRobot's ACT on colour + state, CPU, offline: make train-act [DATASET_DIR=…] [STEPS=…] [ARGS=…]
	$(PY) -m pipeline.lerobot_tools train act $(LR_DATASET) --steps $(STEPS) -- $(ARGS)

train-diffusion: lr-dataset  ## LeRobot's Diffusion Policy on colour + state, CPU, offline (as train-act)
	$(PY) -m pipeline.lerobot_tools train diffusion $(LR_DATASET) --steps $(STEPS) -- $(ARGS)

viz: lr-dataset  ## rerun recording of one episode (colour, depth, state, action): make viz EPISODE=k -> outputs/viz/*.rrd
	$(PY) -m pipeline.lerobot_tools viz $(LR_DATASET) --episode $(EPISODE) --out $(VIZ_OUT)

# RISE-2 learning proof: the reach task (toys at random 3-D positions), converted, then RISE-2 vs diffusion.
REACH_DIR ?= data/reach
REACH_OUT ?= outputs/reach
LEARN_STEPS ?= 2000
.PHONY: rise2-learning
$(REACH_DIR)/dataset.yaml:
	$(PY) -m tools.sample --reach --out $(REACH_DIR)
$(REACH_OUT)/meta/info.json: $(REACH_DIR)/dataset.yaml
	$(PY) -m pipeline adapt $(REACH_DIR) $(REACH_OUT) --overwrite $(if $(WORKERS),--workers $(WORKERS))

rise2-learning: $(REACH_OUT)/meta/info.json  ## RISE-2 vs diffusion vs hold-pose on the reach task (CPU, ~75 min at LEARN_STEPS=2000) -> outputs/rise2_learning.json
	$(PY) -m lerobot_policy_rise2.learning --dataset-root $(REACH_OUT) --steps $(LEARN_STEPS) $(ARGS)

PLAY ?= $(SAMPLE_DIR)/play
CN_OUT = $(if $(filter command line,$(origin OUT)),$(OUT),outputs/controlnet)

bench-refine:  ## diffusion refiner time/memory per frame (tiny models; ARGS=--full-size for SD 1.5's architecture)
	$(PY) -m tools.controlnet bench $(ARGS)

tiny-sd:  ## a tiny RANDOM Stable-Diffusion-shaped base model for CPU demos -> outputs/tiny-sd
	$(PY) -m tools.controlnet tiny-base outputs/tiny-sd

train-controlnet: $(if $(filter $(SAMPLE_DIR)/play,$(PLAY)),$(SAMPLE_DIR)/dataset.yaml)  ## make train-controlnet PLAY=<play dataset(s)> BASE=<SD 1.5 folder> OUT=<folder>
	@test -n "$(BASE)" || { echo "BASE=<local Stable Diffusion 1.5 folder> is required (make tiny-sd writes a" \
	  "tiny random one for CPU demos: BASE=outputs/tiny-sd)"; exit 2; }
	$(PY) -m tools.controlnet train $(PLAY) --base $(BASE) --out $(CN_OUT) $(ARGS)

lint:
	.venv/bin/ruff check .

clean:
	rm -rf outputs data/sample data/sample_hard
