#!/usr/bin/env bash
# `make reproduce-libero [SMOKE=1]`: the paper's LIBERO chain, annotate -> train -> eval -> table.
#
# SMOKE=1: the same chain on a CPU with tiny random-weight models and no network, on a small LIBERO-format
# dataset made here in LIBERO's own simulator by a scripted expert that does the tasks (real grasps,
# releases and stages; docs/eval-annotate.md).
# Without SMOKE: the real run (prerequisites printed below). Both resume where a killed run stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
SAM3D=("$PY" -m sam3d.cli)
SMOKE=${SMOKE:-}
step() { printf '\n== %s\n' "$*"; }

if [ -n "$SMOKE" ]; then
  OUT=${REPRO_DIR:-runs/reproduce-libero-smoke}
  cat <<MSG
reproduce-libero SMOKE=1: CPU only, tiny random-weight models, no network; output in $OUT.
Prerequisites: the venv with the libero extra (make install) and headless GL (Debian: libegl1 libegl-mesa0
libgl1-mesa-dri libopengl0). The dataset is made here by the LIBERO simulator.
MSG
  export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
  rm -rf "$OUT"   # a smoke run always starts from scratch (minutes)
  mkdir -p "$OUT"
  step "1/5 dataset: the scripted expert doing libero_object tasks 0 and 1 in LIBERO's simulator (LeRobot v3)"
  "$PY" -m sam3d.train.eval.libero_expert_episodes "$OUT/dataset" --suite object --tasks 0 1 --episodes 1
  step "2/5 annotate (tiny preset: rules for subtasks, tiny Grounding DINO / SAM2 / SAM 3D teacher)"
  "${SAM3D[@]}" annotate "$OUT/dataset" --out "$OUT/store" --preset tiny
  step "3/5 train (tiny preset)"
  "${SAM3D[@]}" train --cache "$OUT/store" --out "$OUT/run" --preset tiny
  step "4/5 export a plain lerobot pi0 checkpoint (projector dropped)"
  "${SAM3D[@]}" export "$OUT/run" --out "$OUT/policy"
  step "5/5 eval in LIBERO: libero_object tasks 0,1, 1 trial each, 20 policy steps (not the protocol)"
  "${SAM3D[@]}" eval libero --policy "$OUT/policy" --suite object --tasks 0,1 --trials 1 --max-steps 20 \
    --videos 1 --device cpu --out "$OUT/eval"
else
  OUT=${REPRO_DIR:-runs/reproduce-libero}
  DATASET=${LIBERO_DATASET:-lerobot/libero}
  TEACHER=${SAM3D_TEACHER:-}
  cat <<MSG
reproduce-libero: the paper's LIBERO result (Table 1). Output in $OUT. Prerequisites:
  - GPUs: annotation runs on any CUDA GPU (hours on one H100 for LIBERO's 547k camera-frames); training is
    openpi's pi0_libero recipe (batch 32, 30k steps, bf16, full fine-tuning: >= 80 GB per GPU, or several
    GPUs with FSDP; see docs/train.md); evaluation renders on the CPU (EGL) or GPU.
  - the dataset: LIBERO_DATASET=$DATASET (a local LeRobot v3 root, or the hub id, downloaded beforehand:
    huggingface-cli download --repo-type dataset lerobot/libero).
  - weights, downloaded or local: pi0 base (lerobot/pi0_base), SAM2.1 (facebook/sam2.1-hiera-large),
    Grounding DINO (IDEA-Research/grounding-dino-base), and SAM 3D's teacher converted once with
    \`sam3d teacher convert\` from facebook/sam-3d-objects' ss_generator.ckpt: SAM3D_TEACHER=<folder>.
  - the libero extra and headless GL libraries (make install; see docs/eval.md).
MSG
  if [ -z "$TEACHER" ]; then
    echo "error: set SAM3D_TEACHER to the converted SAM 3D teacher folder (sam3d teacher convert)" >&2
    exit 2
  fi
  mkdir -p "$OUT"
  step "1/4 annotate $DATASET"
  "${SAM3D[@]}" annotate "$DATASET" --out "$OUT/store" --preset default --teacher "$TEACHER"
  step "2/4 train (pi0_libero recipe + alignment)"
  resume=(); [ -e "$OUT/run/checkpoints/last" ] && resume=(--resume)
  "${SAM3D[@]}" train --cache "$OUT/store" --out "$OUT/run" --preset pi0_libero "${resume[@]}"
  "${SAM3D[@]}" export "$OUT/run" --out "$OUT/policy" --overwrite
  step "3/4 eval: the four suites, 50 trials x 10 tasks each (openpi's protocol)"
  "${SAM3D[@]}" eval libero --policy "$OUT/policy" --suite all --out "$OUT/eval"
fi
step "table ($OUT/eval/table.md)"
cat "$OUT/eval/table.md"
