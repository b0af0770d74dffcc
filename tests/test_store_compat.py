"""A store written before the `sam3d` namespace (format 1.0, by `sam3d annotate --preset tiny` on a ROS 1 bag,
kept in tests/fixtures/data/store_v1_0/ with the bag and its mapping) still verifies, still trains, and
annotating the same bag with 1.0's target settings gives the same supervision: the same layout, frame rows,
masks and subtasks (but for the fields added since), and the same targets.

The committed store was written on another machine (an AVX2-only CPU). Its bytes are compared only where no
float arithmetic made them; what floats made (the tokens, the boxes and scores, the masks' thresholded
logits) is compared at the resolution its dtype and its makers allow, because float kernels differ
between CPUs (on AVX-512 a box moves by one float32 ulp and a few hundred fp16 token components by one
fp16 spacing). Byte identity stays where one machine writes both sides (tests/annotate/pipeline)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "data" / "store_v1_0"
# The files whose contents depend only on the data, the models and the code (not on paths or clocks).
STABLE = ("subtasks", "frames", "tokens")
# Frame-row columns no float arithmetic decides (given the detections, whose scores are far from the
# thresholds): compared exactly.
EXACT_COLUMNS = ("episode_index", "frame_index", "index", "camera", "subtask_index", "has_target")
# Boxes and scores are float32 outputs of the detector and the tracker: between CPUs they differ by an ulp
# or so (measured: one ulp, 3.8e-6 px on a coordinate of 27); 1e-5 relative is about 80 ulps.
FLOAT32_RTOL = 1e-5
# Masks are SAM2 logits thresholded at 0. Across CPUs the logits differ by about 3e-9 (forced AVX2 kernels
# against AVX-512 on this bag), and the pixel nearest the threshold is 3.4e-8 away: no pixel flips between
# those two, but on a third kind of CPU one could. A mask may differ in this many pixels; a row whose mask
# differs may differ in its token cells (at most 4 per flipped pixel: a pixel covers at most 2 x 2 student
# cells) and its tight box by a pixel. Everything else about it is held as tightly as the others.
MASK_FLIPS = 2
CELLS_PER_PIXEL = 4
# Tokens are fp16 unit rows: every component is below 1 in magnitude, where fp16's spacing is at most
# 2^-11. The float32 values behind them differ by about 1e-6 between CPUs, so a stored component can land
# one spacing away (measured: at most 2^-12 here); two spacings of the top binade leave a margin, and a
# change to the teacher or the resampling moves components by 1e-2 and more.
TOKEN_ATOL = 2**-10


def _sam3d(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sam3d.cli", *args], capture_output=True, text=True, timeout=900
    )


@pytest.fixture
def old_store(tmp_path) -> Path:
    store = tmp_path / "store"
    shutil.copytree(FIXTURE / "store", store)
    return store


def test_old_store_verifies_and_trains(tmp_path, old_store):
    res = _sam3d("verify", str(old_store))
    assert res.returncode == 0, res.stdout + res.stderr
    run = tmp_path / "run"
    res = _sam3d("train", "--cache", str(old_store), "--out", str(run), "--preset", "tiny", "--steps", "2")
    assert res.returncode == 0, res.stdout + res.stderr
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert metrics and all("loss" in m for m in metrics)
    assert (run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


# The settings that reproduce a format-1.0 store's targets: the full-frame DINOv2 teacher without projection
# (the 1.0 defaults; today's default is SAM 3D's crop view) and the token rule without the small-object
# fallback. At these values the steps' configs (and so their hashes) are what 1.0 recorded.
V1_0_TARGETS = ("--teacher-mode", "full", "--no-teacher-projection", "--token-fallback", "none")
# What format 1.1 added to each subtasks file: the dataset's own text when an override replaced it, each
# subtask's kind, and the evidence behind each boundary.
NEW_SUBTASK_KEYS = ("source_instruction", "boundaries")


def _tokens(path: Path) -> tuple[np.ndarray, dict]:
    """The float16 token rows of a pack and its metadata."""
    from safetensors import safe_open

    with safe_open(str(path), "np") as f:
        assert list(f.keys()) == ["tokens"], path
        return f.get_tensor("tokens"), f.metadata()


def _compare_episode(old: Path, new: Path, episode: str) -> dict[str, int]:
    """Frame rows and token packs of one episode, old against new (see the module docstring). Returns the
    number of mask pixels and token cells that differed."""
    import pyarrow.parquet as pq

    from sam3d.schemas.codec import bitmap_unpack, rle_decode

    rel = f"frames/chunk-000/{episode}.parquet"
    was, now = pq.read_table(old / rel), pq.read_table(new / rel)
    assert now.schema == was.schema, rel
    was, now = was.to_pylist(), now.to_pylist()
    assert len(now) == len(was), rel
    pack = f"tokens/chunk-000/{episode}.safetensors"
    (t_was, meta_was), (t_now, meta_now) = (_tokens(s / pack) for s in (old, new))
    assert t_now.dtype == t_was.dtype == np.float16 and meta_now == meta_was
    assert t_now.shape[1] == t_was.shape[1]
    flipped = cells = 0
    for a, b in zip(was, now, strict=True):
        where = f"{rel} frame {a['frame_index']} {a['camera']}"
        assert {k: b[k] for k in EXACT_COLUMNS} == {k: a[k] for k in EXACT_COLUMNS}, where
        size = (a["mask_height"], a["mask_width"])
        assert (b["mask_height"], b["mask_width"]) == size, where
        flips = int((rle_decode(a["mask_rle"], size) != rle_decode(b["mask_rle"], size)).sum())
        assert flips <= MASK_FLIPS, f"{where}: {flips} mask pixels differ"
        n = 8 * len(a["token_mask"])
        ca, cb = bitmap_unpack(a["token_mask"], n), bitmap_unpack(b["token_mask"], n)
        moved = int((ca != cb).sum())
        assert moved <= CELLS_PER_PIXEL * flips, f"{where}: {moved} token cells differ, {flips} mask pixels"
        for key, px in (("box", 1.0), ("score", 0.0)):
            if a[key] is None:
                assert b[key] is None, where
                continue
            np.testing.assert_allclose(
                b[key], a[key], rtol=FLOAT32_RTOL, atol=px if flips else 1e-6, err_msg=f"{where}: {key}"
            )
        # The targets of the cells both rows have, in raster order within each row's slice of the pack.
        ta = t_was[a["token_offset"] : a["token_offset"] + a["token_count"]].astype(np.float32)
        tb = t_now[b["token_offset"] : b["token_offset"] + b["token_count"]].astype(np.float32)
        assert len(ta) == ca.sum() and len(tb) == cb.sum(), where
        both = ca & cb
        np.testing.assert_allclose(
            tb[both[cb]], ta[both[ca]], rtol=0, atol=TOKEN_ATOL, err_msg=f"{where}: tokens"
        )
        flipped, cells = flipped + flips, cells + moved
    if not cells:
        assert t_now.shape == t_was.shape
    return {"pixels": flipped, "cells": cells}


def test_annotating_the_same_bag_gives_the_same_supervision(tmp_path):
    """The layout and subtasks exactly (but for the 1.1 fields); frame rows, masks and targets to the
    resolution their floats allow (`_compare_episode`)."""
    out = tmp_path / "store"
    res = _sam3d(
        "annotate", str(FIXTURE / "run.bag"), "--mapping", str(FIXTURE / "mapping.toml"),
        "--out", str(out), "--preset", "tiny", "--models-dir", str(tmp_path / "models"), "--no-progress",
        *V1_0_TARGETS,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    old, new = FIXTURE / "store", out

    def layout(store):
        return sorted(
            p.relative_to(store) for kind in STABLE for p in (store / kind).rglob("*") if p.is_file()
        )

    files = layout(old)
    assert len(files) == 6 and layout(new) == files
    differed = {"pixels": 0, "cells": 0}
    for rel in files:
        if rel.parts[0] == "frames":
            for k, v in _compare_episode(old, new, rel.stem).items():
                differed[k] += v
        if rel.parts[0] != "subtasks":
            continue
        was, now = json.loads((old / rel).read_text()), json.loads((new / rel).read_text())
        assert now["source_instruction"] is None and now["boundaries"] == []  # one subtask each
        assert [s.pop("kind") for s in now["subtasks"]] == ["grasp"] * len(was["subtasks"])
        assert {k: v for k, v in now.items() if k not in NEW_SUBTASK_KEYS} == was, rel

    # The journal's `done` lines: the same events, files and counts. Their sha256 are of files floats made
    # here (and of the subtasks files, which changed): each must be the new file's, not the old one's.
    from sam3d.schemas.fileio import sha256_file

    def journal(store):
        lines = [json.loads(line) for line in (store / "journal.jsonl").read_text().splitlines()]
        for e in lines:
            for k, digest in e["files"].items():
                if store == new:
                    assert sha256_file(store / k) == digest, k
            e["files"] = sorted(e["files"])
            if differed["cells"]:
                e.pop("tokens")
        return lines

    assert journal(new) == journal(old)
    m_old, m_new = (json.loads((s / "manifest.json").read_text()) for s in (old, new))

    def records(m):
        out = []
        for s in m["steps"]:
            # The tiny random teacher's file sha256 differs: its folder now also holds SAM 3D's mask branch
            # (the image branch's weights, which made these targets, are drawn first and are unchanged).
            config = {k: v for k, v in s["config"].items() if k != "weights_sha256"}
            out.append((s["name"], config, [Path(i).name for i in s["model_ids"]]))  # ids: local paths
        return out

    assert records(m_new) == records(m_old)
    # The grounding step's config hash is 1.0's; the subtasks step's version moved (1+1 -> 1+2: the
    # kind-aware assignment), so its cache entry is a new one.
    assert m_new["steps"][1]["config_hash"] == m_old["steps"][1]["config_hash"]
    assert [s["version"] for s in m_new["steps"]][1:] == [s["version"] for s in m_old["steps"]][1:]
