#!/usr/bin/env bash
# `make reproduce-calvin [SMOKE=1]`: the paper's CALVIN ABC->D chain, annotate -> train -> eval -> table.
#
# SMOKE=1: the same chain on a CPU with tiny random-weight models and no network, on a small dataset in
# CALVIN's own layout rendered here by CALVIN's simulator (env D, scripted motions, CALVIN's instructions),
# evaluated in env D built from calvin_env's configs (a few chains, few steps: not the protocol).
# Without SMOKE: the real run (prerequisites printed below). Both need `make install-calvin`.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
SAM3D=("$PY" -m sam3d.cli)
SMOKE=${SMOKE:-}
step() { printf '\n== %s\n' "$*"; }

if ! "$PY" -c 'import pybullet, calvin_env, calvin_agent' >/dev/null 2>&1; then
  echo "error: CALVIN is not installed in this venv; run make install-calvin first (docs/calvin.md)" >&2
  exit 4
fi
if [ -n "$SMOKE" ]; then
  OUT=${REPRO_DIR:-runs/reproduce-calvin-smoke}
  cat <<MSG
reproduce-calvin SMOKE=1: CPU only, tiny random-weight models, no network; output in $OUT.
Prerequisites: make install-calvin and headless GL (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0).
The dataset is rendered here by CALVIN's simulator (env D).
MSG
  export HF_HUB_OFFLINE=1
  rm -rf "$OUT"   # a smoke run always starts from scratch (minutes)
  mkdir -p "$OUT"
  step "1/6 dataset: scripted rollouts in env D, written in CALVIN's layout ($OUT/dataset/training)"
  "$PY" -m sam3d.train.eval.calvin_rollouts "$OUT/dataset" --windows 2 --steps 16
  step "2/6 inspect the CALVIN episodes"
  "${SAM3D[@]}" ingest inspect "$OUT/dataset/training"
  step "3/6 annotate (tiny preset: rules for subtasks, tiny Grounding DINO / SAM2 / SAM 3D teacher)"
  "${SAM3D[@]}" annotate "$OUT/dataset/training" --out "$OUT/store" --preset tiny
  step "4/6 train (tiny_calvin preset: the tiny one with room for robot_obs's 15 values)"
  "${SAM3D[@]}" train --cache "$OUT/store" --out "$OUT/run" --preset tiny_calvin
  step "5/6 export a plain lerobot pi0 checkpoint (projector dropped)"
  "${SAM3D[@]}" export "$OUT/run" --out "$OUT/policy"
  step "6/6 eval in env D from calvin_env's configs: official chains 0 and 1, 10 steps per subtask (not the protocol)"
  "${SAM3D[@]}" eval calvin --policy "$OUT/policy" --chains 2 --ep-len 10 --device cpu --out "$OUT/eval"
else
  OUT=${REPRO_DIR:-runs/reproduce-calvin}
  DATASET=${CALVIN_DATASET:-}
  TEACHER=${SAM3D_TEACHER:-}
  WORKERS=${CALVIN_WORKERS:-8}
  cat <<MSG
reproduce-calvin: the paper's CALVIN ABC->D result (average length 4.11 over 500 chains). Output in $OUT.
Prerequisites:
  - the dataset: CALVIN_DATASET=<task_ABC_D folder>, downloaded beforehand from the CALVIN authors (the
    calvin repository's dataset/download_data.sh ABC; about 517 GB); training reads its training/ split.
  - GPUs: annotation on any CUDA GPU; training is pi0 full fine-tuning (>= 80 GB per GPU, or several with
    FSDP; docs/train.md); evaluation renders on the CPU (EGL), CALVIN_WORKERS=$WORKERS simulator processes.
  - weights, downloaded or local: pi0 base (lerobot/pi0_base), SAM2.1 (facebook/sam2.1-hiera-large),
    Grounding DINO (IDEA-Research/grounding-dino-base), and SAM 3D's teacher converted once with
    \`sam3d teacher convert\` from facebook/sam-3d-objects' ss_generator.ckpt: SAM3D_TEACHER=<folder>.
  - make install-calvin (pybullet, calvin_env, calvin_agent in this venv; docs/calvin.md).
MSG
  if [ -z "$DATASET" ] || [ -z "$TEACHER" ]; then
    echo "error: set CALVIN_DATASET (the task_ABC_D folder) and SAM3D_TEACHER (sam3d teacher convert)" >&2
    exit 2
  fi
  mkdir -p "$OUT"
  step "1/4 annotate $DATASET/training"
  "${SAM3D[@]}" annotate "$DATASET/training" --out "$OUT/store" --preset default --teacher "$TEACHER"
  step "2/4 train (pi0 + alignment; openpi's pi0_libero recipe: the paper publishes no CALVIN recipe)"
  resume=(); [ -e "$OUT/run/checkpoints/last" ] && resume=(--resume)
  "${SAM3D[@]}" train --cache "$OUT/store" --out "$OUT/run" --preset pi0_libero "${resume[@]}"
  "${SAM3D[@]}" export "$OUT/run" --out "$OUT/policy" --overwrite
  step "3/4 eval: the official protocol, 1000 chains in env D (the first 500 are the paper's comparison)"
  "${SAM3D[@]}" eval calvin --policy "$OUT/policy" --dataset "$DATASET" --workers "$WORKERS" --out "$OUT/eval"
fi
step "table ($OUT/eval/table.md)"
cat "$OUT/eval/table.md"
