# dpsr as a Makefile pipeline: frames -> depth.h5 -> track.h5 -> fit.h5 -> render/ -> report/, with the
# COLMAP baseline beside it. Each target depends on its inputs, so `make` re-runs only what changed.
#
#   make -C examples                       a synthetic corridor (generated once), fast preset
#   make -C examples SCENE=/data/rgbd_dataset_freiburg2_desk OUT=out/tum
#   make -C examples colmap-fit            the paper's "w COLMAP" row: local fields on COLMAP's fixed poses
#   make -C examples clean
#
# Variables, all overridable on the command line:
#   SCENE     frames: a folder of images, a video, a `dpsr synth` scene or a TUM RGB-D folder
#   GT        ground truth for the report (TUM folder, dpsr scene, transforms.json, TUM file) [SCENE];
#             without any, the report scores the held-out views against the frames
#   OUT       where the artifacts go
#   PRESET    fit schedule: fast | default | quality
#   DEVICE    auto | cpu | cuda
#   FIT_SIZE  working size of fit and render (depth and track work at --max-side 320)
#   CAMERA    for frames without a calibration file: "--fov DEG" or "--intrinsics fx,fy,cx,cy"
#   EXPORT_SIDE  longest side of the exported images for nerfstudio / gsplat / COLMAP (0: the original size)
#   SYNTH     how the default corridor is generated
SCENE    ?= corridor
GT       ?= $(SCENE)
OUT      ?= out/$(notdir $(abspath $(SCENE)))
PRESET   ?= fast
DEVICE   ?= auto
SEED     ?= 0
FIT_SIZE ?= 96x72
CAMERA   ?=
EXPORT_SIDE ?= 0
SYNTH    ?= --frames 60 --size 320x240 --distance 12 --seed 0
DPSR     ?= $(if $(wildcard ../.venv/bin/dpsr),../.venv/bin/dpsr,dpsr)

# The frame files (ground-truth depth maps excluded) and their folders, or the video: editing or touching a frame,
# or adding or removing one (which changes its folder's mtime), re-runs depth and everything after it.
FRAMES := $(shell if test -d $(SCENE); then find $(SCENE) -path '*/depth' -prune -o -type f \( -iname '*.png' -o -iname '*.jpg' -o -iname '*.jpeg' \) -print | sort; elif test -f $(SCENE); then echo $(SCENE); fi)
STAMP  := $(OUT)/.frames
# Ground truth for the report: GT as given, or else SCENE when it holds some as `dpsr evaluate --gt` reads it
# (groundtruth.txt, transforms.json or a COLMAP model). Footage without any (or GT=) gets a report of its
# held-out views against the frames, and no COLMAP run, which nothing could score.
HAS_GT = $(if $(GT),$(if $(filter-out file default,$(origin GT)),given,$(wildcard $(addprefix $(GT)/,groundtruth.txt \
  transforms.json images.txt images.bin sparse/images.txt sparse/images.bin sparse/0/images.txt sparse/0/images.bin))))
# Depth is scored only where the ground truth has depth (a dpsr scene's depth/, a TUM folder's depth.txt).
DEPTH_EVAL = $(if $(wildcard $(GT)/depth $(GT)/depth.txt),--depth $(OUT)/depth.h5 --depth $(OUT)/fit.h5)
POSE_EVAL = --gt $(GT) --poses $(OUT)/fit.h5 --poses $(OUT)/track.h5 --against colmap --colmap $(OUT)/colmap.h5 $(DEPTH_EVAL)

.PHONY: all report export colmap-fit clean
all: report export
report: $(OUT)/report/metrics.json
# The fit's refined poses and its frames, for nerfstudio / gsplat (nerfstudio/) and COLMAP (colmap/sparse/0).
export: $(OUT)/export/colmap/sparse/0/images.bin $(OUT)/export/nerfstudio/transforms.json
colmap-fit: $(OUT)/report_colmap/metrics.json

corridor:
	$(DPSR) synth corridor --scene corridor $(SYNTH)

$(STAMP): $(FRAMES) $(if $(wildcard $(SCENE)/.),$(sort $(dir $(FRAMES)))) | $(SCENE)
	@mkdir -p $(OUT)
	@touch $@

$(OUT)/depth.h5: $(STAMP)
	$(DPSR) depth $(SCENE) --device $(DEVICE) --overwrite -o $@ $(CAMERA)

$(OUT)/track.h5: $(OUT)/depth.h5
	$(DPSR) track $(SCENE) --depth $< -o $@ --export-tum $(OUT)/track.txt $(CAMERA)

$(OUT)/colmap.h5: $(STAMP)
	$(DPSR) track $(SCENE) --method colmap -o $@ $(CAMERA)

$(OUT)/fit.h5: $(OUT)/track.h5 $(OUT)/depth.h5
	$(DPSR) fit $(SCENE) --track $(OUT)/track.h5 --depth $(OUT)/depth.h5 --preset $(PRESET) --size $(FIT_SIZE) --device $(DEVICE) --seed $(SEED) -o $@ $(CAMERA)

$(OUT)/fit_colmap.h5: $(OUT)/colmap.h5 $(OUT)/depth.h5
	$(DPSR) fit $(SCENE) --track $(OUT)/colmap.h5 --freeze-poses --depth $(OUT)/depth.h5 --preset $(PRESET) --size $(FIT_SIZE) --device $(DEVICE) --seed $(SEED) -o $@ $(CAMERA)

$(OUT)/render/render.h5: $(OUT)/fit.h5
	$(DPSR) render $< --frames test --device $(DEVICE) -o $(OUT)/render
	$(DPSR) render $< --path smooth --device $(DEVICE) -o $(OUT)/path --video $(OUT)/path.mp4

$(OUT)/render_colmap/render.h5: $(OUT)/fit_colmap.h5
	$(DPSR) render $< --frames test --device $(DEVICE) -o $(OUT)/render_colmap

# The track beside the fit it started from: the report shows what the fit changed.
$(OUT)/report/metrics.json: $(OUT)/fit.h5 $(OUT)/render/render.h5 $(if $(HAS_GT),$(OUT)/track.h5 $(OUT)/colmap.h5 $(OUT)/depth.h5)
	$(DPSR) -q evaluate $(if $(HAS_GT),$(POSE_EVAL)) --frames $(SCENE) --render $(OUT)/render/render.h5 -o $(OUT)/report
	@cat $(OUT)/report/report.md

$(OUT)/report_colmap/metrics.json: $(OUT)/fit_colmap.h5 $(OUT)/render_colmap/render.h5
	$(DPSR) -q evaluate $(if $(HAS_GT),--gt $(GT) --poses $(OUT)/fit_colmap.h5) --frames $(SCENE) --render $(OUT)/render_colmap/render.h5 -o $(OUT)/report_colmap
	@cat $(OUT)/report_colmap/report.md

$(OUT)/export/colmap/sparse/0/images.bin: $(OUT)/fit.h5
	$(DPSR) -q export $< --format colmap --max-side $(EXPORT_SIDE) -o $(OUT)/export/colmap

$(OUT)/export/nerfstudio/transforms.json: $(OUT)/fit.h5
	$(DPSR) -q export $< --format nerfstudio --max-side $(EXPORT_SIDE) -o $(OUT)/export/nerfstudio

clean:
	rm -rf $(OUT)
