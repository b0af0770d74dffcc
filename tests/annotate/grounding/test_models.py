"""Model loading: the tiny preset goes through the same path as a real checkpoint, and a folder that does
not hold what is expected is an error naming the missing file or tensor, never a random model."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from sam3d.annotate.grounding.detect import load_detector
from sam3d.annotate.grounding.instances import Detection
from sam3d.annotate.grounding.models import ModelLoadError, resolve_model_folder
from sam3d.annotate.grounding.segment import load_segmenter
from sam3d.annotate.grounding.tiny import build_tiny
from sam3d.device import DeviceError, resolve_dtype


def _copy(src, tmp_path, name):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def test_tiny_preset_loads_back_identically(tiny_models, detector, segmenter, tmp_path):
    from transformers import GroundingDinoForObjectDetection, Sam2Model, Sam2VideoModel

    assert isinstance(detector.model, GroundingDinoForObjectDetection)
    assert isinstance(segmenter.image_model, Sam2Model) and isinstance(segmenter.video_model, Sam2VideoModel)
    # What was loaded is what is on disk, tensor for tensor (nothing was re-initialised).
    on_disk = load_file(tiny_models.detector / "model.safetensors")
    state = detector.model.state_dict()
    for key, value in on_disk.items():
        assert torch.equal(state[key], value), key
    video_disk = load_file(tiny_models.segmenter / "model.safetensors")
    for key, value in segmenter.image_model.state_dict().items():
        assert torch.equal(value, video_disk[key]), key  # Sam2Model's weights are the video checkpoint's
    # Rebuilding with the same seed is deterministic; build_tiny reuses a complete folder.
    again = build_tiny(tmp_path / "again")
    assert load_detector(again.detector, device="cpu").weights_sha256 == detector.weights_sha256
    mtime = (again.segmenter / "model.safetensors").stat().st_mtime_ns
    assert build_tiny(tmp_path / "again").segmenter == again.segmenter
    assert (again.segmenter / "model.safetensors").stat().st_mtime_ns == mtime
    assert len(detector.weights_sha256) == 64 and detector.weights_sha256 != segmenter.weights_sha256


@pytest.mark.parametrize(
    ("which", "remove", "message"),
    [
        ("detector", "model.safetensors", "missing model.safetensors"),
        ("detector", "config.json", "missing config.json"),
        ("detector", "tokenizer.json", "missing tokenizer.json"),
        ("detector", "processor_config.json", "missing preprocessor_config.json"),
        ("segmenter", "model.safetensors", "missing model.safetensors"),
        ("segmenter", "processor_config.json", "missing preprocessor_config.json"),
    ],
)
def test_missing_file_is_named(tiny_models, tmp_path, which, remove, message):
    folder = _copy(getattr(tiny_models, which), tmp_path, which)
    (folder / remove).unlink()
    load = load_detector if which == "detector" else load_segmenter
    with pytest.raises(ModelLoadError, match=message) as err:
        load(folder, device="cpu")
    assert str(folder) in str(err.value)


def test_missing_shard_is_named(tiny_models, tmp_path):
    folder = _copy(tiny_models.segmenter, tmp_path, "sharded")
    tensors = load_file(folder / "model.safetensors")
    keys = sorted(tensors)
    half = len(keys) // 2
    save_file({k: tensors[k] for k in keys[:half]}, folder / "model-00001-of-00002.safetensors")
    (folder / "model.safetensors").unlink()
    weight_map = {k: "model-00001-of-00002.safetensors" for k in keys[:half]}
    weight_map |= {k: "model-00002-of-00002.safetensors" for k in keys[half:]}
    (folder / "model.safetensors.index.json").write_text(
        json.dumps({"metadata": {}, "weight_map": weight_map})
    )
    with pytest.raises(ModelLoadError, match="missing model-00002-of-00002.safetensors"):
        load_segmenter(folder, device="cpu")


def test_incomplete_weights_are_an_error_not_a_random_model(tiny_models, tmp_path):
    """transformers' from_pretrained would initialise the absent tensors randomly and only warn."""
    folder = _copy(tiny_models.segmenter, tmp_path, "partial")
    tensors = load_file(folder / "model.safetensors")
    dropped = sorted(k for k in tensors if k.startswith("memory_encoder."))
    assert dropped
    save_file({k: v for k, v in tensors.items() if k not in dropped}, folder / "model.safetensors")
    with pytest.raises(ModelLoadError, match=r"missing .*memory_encoder\.") as err:
        load_segmenter(folder, device="cpu")
    assert "Sam2VideoModel" in str(err.value) and f"{len(dropped)} missing" in str(err.value)

    det = _copy(tiny_models.detector, tmp_path, "det_partial")
    tensors = load_file(det / "model.safetensors")
    key = next(k for k in sorted(tensors) if "class_embed" in k or "bbox_embed" in k)
    save_file({k: v for k, v in tensors.items() if k != key}, det / "model.safetensors")
    with pytest.raises(ModelLoadError, match="missing"):
        load_detector(det, device="cpu")


def test_wrong_model_type_and_bad_locations(tiny_models, tmp_path):
    with pytest.raises(ModelLoadError, match="model_type 'sam2_video'"):
        load_detector(tiny_models.segmenter, device="cpu")
    with pytest.raises(ModelLoadError, match="model_type 'grounding-dino'"):
        load_segmenter(tiny_models.detector, device="cpu")
    with pytest.raises(ModelLoadError, match="no such folder"):
        load_detector(tmp_path / "nowhere" / "model", device="cpu")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ModelLoadError, match="missing config.json"):
        resolve_model_folder(empty, "detector", ("grounding-dino",))


def test_hub_id_offline_says_how_to_point_at_a_local_copy():
    # conftest sets HF_HUB_OFFLINE=1: a hub id goes through the same resolution, from the local cache only.
    with pytest.raises(ModelLoadError, match="not in the local Hugging Face cache") as err:
        load_detector("IDEA-Research/grounding-dino-base", device="cpu")
    assert "hf download IDEA-Research/grounding-dino-base" in str(err.value)


def test_yolo_world_is_optional_and_says_so(tmp_path):
    # ultralytics (AGPL-3.0) is deliberately not a dependency, so here the import fails.
    try:
        import ultralytics  # noqa: F401

        pytest.skip("ultralytics is installed; this checks the message when it is not")
    except ImportError:
        pass
    from sam3d.annotate.grounding.detect import YoloWorldDetector

    with pytest.raises(ModelLoadError, match="optional package 'ultralytics' \\(AGPL-3.0\\)"):
        YoloWorldDetector.load(tmp_path / "yolov8s-worldv2.pt")


def test_device_and_dtype_options():
    assert resolve_dtype("auto", "cpu") == torch.float32
    assert resolve_dtype("auto", "cuda") == torch.bfloat16
    assert resolve_dtype("bfloat16", "cpu") == resolve_dtype("bf16", "cpu") == torch.bfloat16
    with pytest.raises(DeviceError, match="dtype 'fp8'"):
        resolve_dtype("fp8", "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(DeviceError, match="no CUDA GPU"):
            load_detector("unused/never-resolved", device="cuda")


def test_bfloat16_loading_runs(tiny_models):
    det = load_detector(tiny_models.detector, device="cpu", dtype="bfloat16")
    assert next(det.model.parameters()).dtype == torch.bfloat16
    img = np.full((96, 128, 3), 128, np.uint8)
    hits = det.detect([img], "red cube", box_threshold=0.0, text_threshold=0.0)
    assert len(hits) == 1 and hits[0] and all(isinstance(d, Detection) for d in hits[0])
    seg = load_segmenter(tiny_models.segmenter, device="cpu", dtype="bfloat16")
    assert next(seg.video_model.parameters()).dtype == torch.bfloat16
    frames = np.stack([img] * 4)
    seed = seg.box_masks([img], [(20.0, 20.0, 80.0, 70.0)])[0]
    assert seed.mask.shape == (96, 128) and seed.mask.dtype == bool
    track = seg.open_track(frames, 0, 4)
    track.seed(0, seed.mask)
    mask, logit = track.step(1)
    assert mask.shape == (96, 128) and np.isfinite(logit)


def test_detector_matches_transformers_post_processing(detector):
    """Boxes and scores are Grounding DINO's own (`post_process_grounded_object_detection`), batched."""
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for _ in range(3)]
    ours = detector.detect(imgs, "Red Cube", box_threshold=0.0, text_threshold=0.0)
    proc, model = detector.processor, detector.model
    inputs = proc(images=imgs, text=["red cube."] * 3, return_tensors="pt")
    with torch.inference_mode():
        out = model(**inputs)
    ref = proc.post_process_grounded_object_detection(
        out, inputs["input_ids"], threshold=0.0, text_threshold=0.0, target_sizes=[(96, 128)] * 3
    )
    for mine, theirs in zip(ours, ref, strict=True):
        order = torch.argsort(theirs["scores"], descending=True)
        boxes = theirs["boxes"][order].clamp(min=0)
        boxes[:, 0::2] = boxes[:, 0::2].clamp(max=128)
        boxes[:, 1::2] = boxes[:, 1::2].clamp(max=96)
        keep = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        np.testing.assert_allclose([d.score for d in mine], theirs["scores"][order][keep].numpy(), rtol=1e-5)
        np.testing.assert_allclose([d.box for d in mine], boxes[keep].numpy(), rtol=1e-4, atol=1e-3)
    # Thresholds are honoured: above every score nothing is kept.
    top = max(d.score for hits in ours for d in hits)
    assert detector.detect(imgs, "red cube", box_threshold=top, text_threshold=0.0) == [[], [], []]
