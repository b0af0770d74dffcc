#!/usr/bin/env bash
# `make install-calvin`: CALVIN's simulator (calvin_env) and evaluation package (calvin_agent) in the project's
# venv, next to lerobot on Python 3.12 (docs/calvin.md). Idempotent: a second run checks and returns.
#
# - pybullet 3.2.7 has no Python 3.12 wheel: it is built from PyPI's source once per machine (about 11 minutes
#   on 2 cores) into a wheel cache, SAM3D_WHEELS (default ~/.cache/sam3d-vla/wheels), and installed from it.
# - calvin_env and calvin_agent come from CALVIN_SRC (a folder with calvin_env/ and calvin/calvin_models/;
#   default ../shared/vendor when it exists), else from their repositories at the pinned commits. They are
#   copied into VENV/calvin/ (a source tree stays untouched: pip and calvin write nothing there) and put on
#   the venv's path by a .pth file, without their pip requirements (a Python 3.8 stack: torch 1.13, lightning
#   1.8); what their imports need on this stack is installed below instead.
# - calvin_env logs its own git commit when it makes an env: the copy is made a one-commit git repository
#   named after the upstream commit.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY="$VENV/bin/python"
CALVIN_ENV_REPO=https://github.com/mees/calvin_env
CALVIN_ENV_COMMIT=797142c588c21e76717268b7b430958dbd13bf48
CALVIN_REPO=https://github.com/mees/calvin
CALVIN_COMMIT=fa03f01f19c65920e18cf37398a9ce859274af76
PYBULLET=pybullet==3.2.7
# What calvin_env's and calvin_agent's module imports need that the project's venv lacks (pinned).
RUNTIME_DEPS="hydra-colorlog==1.2.0 colorlog==6.12.0 gitpython==3.2.1 gitdb==4.0.12 smmap==5.0.3 gym==0.26.2 gym-notices==0.1.0 numpy-quaternion==2024.0.13"
WHEELS=${SAM3D_WHEELS:-$HOME/.cache/sam3d-vla/wheels}
DEST="$VENV/calvin"
LOG="$VENV/calvin-install.log"
if [ -z "${CALVIN_SRC:-}" ] && [ -d ../shared/vendor/calvin_env ]; then CALVIN_SRC=../shared/vendor; fi

test -x "$PY" || { echo "error: no venv at $VENV (run make install first)" >&2; exit 1; }
fail() { tail -n 30 "$LOG" >&2; echo "error: $1; the whole output: $LOG" >&2; exit 1; }
: > "$LOG"

# 1. pybullet, from the wheel cache (built there first when absent).
if ! "$PY" -c 'import pybullet' >/dev/null 2>&1; then
  mkdir -p "$WHEELS"
  if ! ls "$WHEELS"/pybullet-3.2.7-*cp312*.whl >/dev/null 2>&1; then
    echo "building pybullet 3.2.7 from source into $WHEELS (once per machine: about 11 minutes on 2 cores)"
    "$PY" -m pip wheel --no-deps "$PYBULLET" -w "$WHEELS" >>"$LOG" 2>&1 || fail "building pybullet failed"
  fi
  "$PY" -m pip install --no-deps --no-index --find-links "$WHEELS" "$PYBULLET" >>"$LOG" 2>&1 \
    || fail "installing pybullet from $WHEELS failed"
fi

# 2. the import-time dependencies, without touching what is installed (--no-deps: each is named).
"$PY" -m pip install -q --no-deps $RUNTIME_DEPS >>"$LOG" 2>&1 || fail "installing calvin's runtime dependencies failed"

# 3. the two source trees, copied (or cloned) into $DEST.
if [ -n "${CALVIN_SRC:-}" ]; then
  for d in calvin_env calvin/calvin_models; do
    test -d "$CALVIN_SRC/$d" || { echo "error: CALVIN_SRC=$CALVIN_SRC has no $d/" >&2; exit 1; }
  done
  fingerprint="src $(cd "$CALVIN_SRC" && find calvin_env calvin/calvin_models -type f -printf '%P %s %T@\n' | sort | sha256sum | cut -c1-16)"
else
  fingerprint="git $CALVIN_ENV_COMMIT $CALVIN_COMMIT"
fi
if [ "$(cat "$DEST/SOURCE" 2>/dev/null || true)" != "$fingerprint" ]; then
  rm -rf "$DEST" && mkdir -p "$DEST"
  if [ -n "${CALVIN_SRC:-}" ]; then
    echo "copying calvin_env and calvin_agent from $CALVIN_SRC into $DEST"
    cp -r "$CALVIN_SRC/calvin_env" "$DEST/calvin_env"
    cp -r "$CALVIN_SRC/calvin/calvin_models" "$DEST/calvin_models"
    chmod -R u+w "$DEST"
    git -C "$DEST/calvin_env" init -q
    git -C "$DEST/calvin_env" add -A
    git -C "$DEST/calvin_env" -c user.name=sam3d -c user.email=sam3d@localhost \
      commit -q -m "calvin_env @ $CALVIN_ENV_COMMIT (copied from $CALVIN_SRC)"
  else
    echo "cloning calvin_env @ ${CALVIN_ENV_COMMIT:0:7} and calvin @ ${CALVIN_COMMIT:0:7} into $DEST"
    { git clone -q "$CALVIN_ENV_REPO" "$DEST/calvin_env" && git -C "$DEST/calvin_env" checkout -q "$CALVIN_ENV_COMMIT" \
      && git clone -q "$CALVIN_REPO" "$DEST/calvin" && git -C "$DEST/calvin" checkout -q "$CALVIN_COMMIT" \
      && mv "$DEST/calvin/calvin_models" "$DEST/calvin_models" && rm -rf "$DEST/calvin"; } >>"$LOG" 2>&1 \
      || fail "cloning CALVIN's repositories failed (no network? set CALVIN_SRC to local copies)"
  fi
  echo "$fingerprint" > "$DEST/SOURCE"
fi
site=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
dest_abs=$(cd "$DEST" && pwd)
printf '%s\n' "$dest_abs/calvin_env" "$dest_abs/calvin_models" > "$site/sam3d-calvin.pth"

# 4. check: the packages import and the protocol's pieces load; the official chains are computed once and
#    kept in $DEST (calvin_agent's get_sequences(1000) takes minutes; the eval reads them from there).
[ -e "$DEST/sam3d-calvin-sequences-1000.json" ] \
  || echo "computing CALVIN's official chains once (get_sequences(1000): 2 to 7 minutes on 2 cores)"
"$PY" -c 'import pybullet, calvin_env, calvin_agent
from sam3d.train.eval.calvin_setup import load_protocol, official_sequences
load_protocol(); official_sequences()' >>"$LOG" 2>&1 \
  || fail "calvin_env / calvin_agent do not import, or the protocol does not load"
echo "CALVIN installed in $VENV: pybullet 3.2.7, calvin_env and calvin_agent from ${CALVIN_SRC:-their repositories} ($DEST)"
