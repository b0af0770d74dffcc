"""Targets: parity of the stored sparse targets with an independent dense reference path, and the
behaviours the pipeline relies on (determinism, batching, modes, projection, bad input)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sam3d.annotate.teacher import (
    TargetConfig,
    TeacherError,
    TeacherInputError,
    load_teacher,
    write_random_teacher,
)
from sam3d.annotate.teacher.geometry import Window, crop_window, full_window
from sam3d.schemas.grid import Letterbox
from sam3d.schemas.manifest import Manifest, SourceRef, StudentGrid, TokenPackSpec
from sam3d.schemas.records import EpisodeSubtasks, Subtask
from sam3d.schemas.store import StoreError, StoreReader, StoreWriter
from sam3d.train.losses import masked_normalized_mse

G = 37
GRID = StudentGrid()


def reference_targets(teacher, frame: np.ndarray, window: Window, antialias: bool = False) -> torch.Tensor:
    """The seed's path, written independently of the product's resampling: dense 37x37 tokens ->
    `F.interpolate` (square frame seen whole) or `F.grid_sample` at the student's cell centres over the
    frame's part of the grid (letterboxed or cropped frames) -> L2 normalise. `L D`."""
    x = teacher.encode(teacher.preprocess(frame, window)[None])[0].permute(2, 0, 1)  # D G G
    h, w = frame.shape[:2]
    if window.content is None and (window.x0, window.y0, window.side) == (0, 0, h) and h == w:
        out = F.interpolate(
            x[None], size=(16, 16), mode="bilinear", align_corners=False, antialias=antialias
        )[0]
    else:
        assert not antialias, "no independent antialiased reference for a non-square resampling"
        cell = window.side / G
        ty = window.y0 + (np.arange(G) + 0.5) * cell
        tx = window.x0 + (np.arange(G) + 0.5) * cell
        r = np.flatnonzero((ty >= 0) & (ty < h))
        c = np.flatnonzero((tx >= 0) & (tx < w))
        kept = x[:, r[0] : r[-1] + 1, c[0] : c[-1] + 1]
        lb = Letterbox.of(h, w, 224, 224)
        centre = (np.arange(16) + 0.5) * 14
        sy = (centre - lb.pad_top) * h / lb.resized_h
        sx = (centre - lb.pad_left) * w / lb.resized_w
        gy = ((sy - ty[r[0]]) / cell + 0.5) / len(r) * 2 - 1
        gx = ((sx - tx[c[0]]) / cell + 0.5) / len(c) * 2 - 1
        grid = torch.from_numpy(np.stack(np.broadcast_arrays(gx[None, :], gy[:, None]), -1)).float()[None]
        out = F.grid_sample(kept[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    return F.normalize(out.flatten(1).T, dim=-1)


def _store(root, ep, cams, targets, dtype):
    """Write the scene's targets (rows in frame-major, camera order) through the real StoreWriter."""
    m = Manifest(
        package_version="0.1.0",
        fps=10,
        episodes=[0],
        cameras=cams,
        source=SourceRef(kind="lerobot", path="sample", fingerprint="0" * 64, dataset_root="sample"),
        teacher=targets["spec"],
        token_pack=TokenPackSpec(dtype=dtype, per_token_scale=dtype == "int8"),
    )
    w = StoreWriter.create(root, m)
    sub = EpisodeSubtasks(
        episode_index=0,
        instruction=ep.instruction,
        length=ep.length,
        backend="ground-truth",
        assignment="single",
        subtasks=[Subtask(text="t", target="t", start_frame=0, end_frame=ep.length - 1)],
    )
    from sam3d.schemas import codec

    rows = []
    for i, tm in enumerate(targets["out"].token_mask):
        t, v = divmod(i, len(cams))
        rows.append(
            {
                "episode_index": 0,
                "frame_index": t,
                "index": t,
                "camera": cams[v],
                "subtask_index": 0,
                "has_target": bool(tm.any()),
                "box": None,
                "score": None,
                "mask_height": 0,
                "mask_width": 0,
                "mask_rle": [],
                "token_mask": codec.bitmap_pack(tm),
            }
        )
    w.write_episode(sub, rows, targets["out"].tokens)
    return StoreReader(root)


@pytest.fixture(scope="module", params=["full", "crop"])
def scene_targets(request, tiny_teacher, scene, batch_of):
    cams = list(scene.frames)
    frames, masks, tms, _ = batch_of(scene, cams)
    cfg = TargetConfig(input_mode=request.param, batch_size=8, projection=False)
    out = tiny_teacher.targets(frames, tms, GRID, cfg, masks)
    # The reference path, one frame at a time.
    ref = np.zeros((len(frames), 256, tiny_teacher.dim), np.float32)
    for i, frame in enumerate(frames):
        if tms[i].any():
            win = full_window(*frame.shape[:2]) if request.param == "full" else crop_window(masks[i])
            ref[i] = reference_targets(tiny_teacher, frame, win).numpy()
    return {
        "mode": request.param,
        "cams": cams,
        "frames": frames,
        "masks": masks,
        "tms": tms,
        "out": out,
        "spec": tiny_teacher.spec(cfg),
        "ref": ref,
    }


@pytest.mark.parametrize("dtype,tol", [("float32", 1e-6), ("float16", 1e-3), ("int8", 1e-3)])
def test_stored_targets_give_the_reference_loss(tmp_path, tiny_teacher, scene, scene_targets, dtype, tol):
    st = scene_targets
    cams, n_v = st["cams"], len(st["cams"])
    reader = _store(tmp_path / "store", scene, cams, st, dtype)
    mask, tokens = reader.lookup(np.arange(scene.length))  # B V L, K D
    np.testing.assert_array_equal(mask.reshape(-1, 256), st["out"].token_mask)
    if st["mode"] == "full":
        np.testing.assert_array_equal(st["out"].token_mask, st["tms"])
    ref = torch.from_numpy(st["ref"].reshape(scene.length, n_v * 256, -1))
    m = torch.from_numpy(mask.reshape(scene.length, n_v * 256))
    assert 20 < int(m.sum()) < m.numel() // 4  # object tokens on every camera, far from all of them
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        pred = torch.randn(scene.length, n_v * 256, tiny_teacher.dim, generator=gen)
        for reduction in ("sum", "mean"):
            stored = masked_normalized_mse(pred, torch.from_numpy(tokens), m, reduction)
            expect = masked_normalized_mse(pred, ref, m, reduction)
            rel = abs(stored.item() - expect.item()) / expect.item()
            assert rel <= tol, f"{dtype} {st['mode']}: relative loss error {rel:.2e} > {tol:g}"


@pytest.mark.parametrize("side", [96, 256])
def test_antialias_option_follows_interpolate(tiny_teacher, side):
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    tm = np.zeros((1, 256), bool)
    tm[0, 40:120] = True
    for aa in (False, True):
        out = tiny_teacher.targets(
            [frame], tm, GRID, TargetConfig(antialias=aa, input_mode="full", projection=False)
        )
        ref = reference_targets(tiny_teacher, frame, full_window(side, side), antialias=aa)[tm[0]]
        torch.testing.assert_close(torch.from_numpy(out.tokens[0]), ref, atol=1e-5, rtol=0)
    plain = tiny_teacher.targets([frame], tm, GRID, TargetConfig(input_mode="full", projection=False)).tokens[
        0
    ]
    smooth = tiny_teacher.targets(
        [frame], tm, GRID, TargetConfig(antialias=True, input_mode="full", projection=False)
    ).tokens[0]
    assert np.abs(plain - smooth).max() > 1e-3  # the option changes something


def test_targets_are_unit_deterministic_and_batch_independent(tiny_teacher, scene, batch_of):
    frames, masks, tms, _ = batch_of(scene, frames=range(2))
    a = tiny_teacher.targets(
        frames, tms, GRID, TargetConfig(batch_size=4, input_mode="full", projection=False)
    )
    b = tiny_teacher.targets(
        frames, tms, GRID, TargetConfig(batch_size=4, input_mode="full", projection=False)
    )
    c = tiny_teacher.targets(
        frames, tms, GRID, TargetConfig(batch_size=1, input_mode="full", projection=False)
    )
    for x, y, z, tm in zip(a.tokens, b.tokens, c.tokens, tms, strict=True):
        assert x.shape == (tm.sum(), tiny_teacher.dim) and x.dtype == np.float32
        np.testing.assert_array_equal(x, y)  # bit for bit, same input and batching
        np.testing.assert_allclose(x, z, atol=2e-5)  # other batch composition: float rounding only
        np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-5)


def test_mixed_camera_batches_equal_per_camera_runs(tiny_teacher, scene, batch_of):
    frames, _, tms, cams = batch_of(scene, frames=range(2))
    mixed = tiny_teacher.targets(
        frames, tms, GRID, TargetConfig(batch_size=16, input_mode="full", projection=False)
    )
    for cam in set(cams):
        idx = [i for i, c in enumerate(cams) if c == cam]
        alone = tiny_teacher.targets(
            [frames[i] for i in idx],
            tms[idx],
            GRID,
            TargetConfig(batch_size=16, input_mode="full", projection=False),
        )
        for j, i in enumerate(idx):
            np.testing.assert_allclose(mixed.tokens[i], alone.tokens[j], atol=2e-5)


def test_frames_without_object_tokens_never_reach_the_network(tiny_teacher, scene, batch_of):
    frames, _, tms, _ = batch_of(scene, frames=range(2))
    tms = tms.copy()
    tms[::2] = False
    seen = []
    hook = tiny_teacher.model.backbone.patch_embed.register_forward_hook(
        lambda m, i, o: seen.append(i[0].shape[0])
    )
    try:
        out = tiny_teacher.targets(
            frames, tms, GRID, TargetConfig(batch_size=2, input_mode="full", projection=False)
        )
    finally:
        hook.remove()
    assert sum(seen) == int(tms.any(1).sum()) and max(seen) <= 2
    assert all(t.shape[0] == 0 for t in out.tokens[::2]) and all(w is None for w in out.windows[::2])


def test_crop_mode_reports_what_the_window_covers(tiny_teacher, scene, batch_of):
    frames, masks, tms, _ = batch_of(scene, frames=[0])
    full = tiny_teacher.targets(frames, tms, GRID, TargetConfig(input_mode="full", projection=False))
    crop = tiny_teacher.targets(frames, tms, GRID, TargetConfig(input_mode="crop", projection=False), masks)
    assert not (crop.token_mask & ~tms).any()  # never adds a cell
    np.testing.assert_array_equal(crop.token_mask, tms & crop.valid)
    for i, w in enumerate(crop.windows):
        assert w == crop_window(masks[i]) and full.windows[i] == full_window(*frames[i].shape[:2])
    both = crop.token_mask & full.token_mask
    i = int(np.argmax(both.sum(1)))
    a = full.tokens[i][both[i][full.token_mask[i]]]
    b = crop.tokens[i][both[i][crop.token_mask[i]]]
    assert np.abs(a - b).max() > 1e-2  # a crop is another view of the object
    with pytest.raises(TeacherInputError, match="pixel mask"):
        tiny_teacher.targets(frames, tms, GRID, TargetConfig(input_mode="crop", projection=False))


def test_projection_switch(tmp_path, tiny_teacher, scene, batch_of):
    frames, _, tms, _ = batch_of(scene, frames=[0])
    off = tiny_teacher.targets(frames, tms, GRID, TargetConfig(projection=False, input_mode="full"))
    on = tiny_teacher.targets(frames, tms, GRID, TargetConfig(projection=True, input_mode="full"))
    assert all(np.abs(a - b).max() > 1e-2 for a, b in zip(off.tokens, on.tokens, strict=True) if len(a))
    assert tiny_teacher.spec(TargetConfig(projection=True, input_mode="full")).projection
    bare = load_teacher(write_random_teacher(tmp_path / "noproj", projection=False))
    assert bare.spec(TargetConfig(input_mode="full", projection=False)).name == "random-tiny"
    with pytest.raises(TeacherError, match="no SAM 3D projection"):
        bare.targets(frames, tms, GRID, TargetConfig(projection=True, input_mode="full"))


def test_bad_inputs_are_named(tiny_teacher, scene, batch_of):
    frames, _, tms, _ = batch_of(scene, ["observation.images.front"], frames=[0, 1])
    padded = tms.copy()
    padded[1, 0] = True  # row 0 of a 96x128 frame is letterbox padding
    with pytest.raises(TeacherInputError, match="frame 1: the token mask marks 1 cells that show no image"):
        tiny_teacher.targets(frames, padded, GRID, TargetConfig(input_mode="full", projection=False))
    with pytest.raises(TeacherInputError, match="token_masks has shape"):
        tiny_teacher.targets(frames, tms[:1], GRID, TargetConfig(input_mode="full", projection=False))
    with pytest.raises(TeacherInputError, match="uint8"):
        tiny_teacher.targets(
            [f.astype(np.float32) for f in frames],
            tms,
            GRID,
            TargetConfig(input_mode="full", projection=False),
        )


def test_spec_describes_the_teacher(tiny_teacher, tiny_teacher_dir):
    from sam3d.schemas.fileio import sha256_file

    spec = tiny_teacher.spec(TargetConfig(input_mode="crop", antialias=True, projection=False))
    assert (spec.dim, spec.patch_grid, spec.block, spec.input_size) == (64, 37, 2, 518)
    assert spec.weights_sha256 == sha256_file(tiny_teacher_dir / "teacher.safetensors")
    assert (spec.input_mode, spec.antialias, spec.projection) == ("crop", True, False)


def test_writer_refuses_int8_that_moves_the_loss(tmp_path, tiny_teacher, scene, scene_targets):
    """int8 with a per-token scale is only as good as a token's largest channel allows: targets with one
    dominant channel lose the rest to rounding, and the writer refuses them (fp16 takes them)."""
    st = dict(scene_targets)
    rng = np.random.default_rng(0)
    bad = []
    for t in st["out"].tokens:
        x = rng.normal(size=t.shape) * 0.01
        x[:, 0] = 1.0
        bad.append((x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32))
    st["out"] = type(st["out"])(
        tokens=bad, token_mask=st["out"].token_mask, valid=st["out"].valid, windows=st["out"].windows
    )
    with pytest.raises(StoreError, match="int8 targets change the alignment loss"):
        _store(tmp_path / "int8", scene, st["cams"], st, "int8")
    assert not (tmp_path / "int8" / "tokens").exists()  # nothing half-written
    _store(tmp_path / "fp16", scene, st["cams"], st, "float16")
    # The teacher's own targets pass, and the pack records the measured error.
    reader = _store(tmp_path / "ok", scene, st["cams"], scene_targets, "int8")
    from sam3d.schemas.store import pack_metadata

    meta = pack_metadata(reader.root / "tokens/chunk-000/episode_000000.safetensors")
    assert float(meta["int8_loss_error"]) <= 1e-3


@pytest.mark.gpu
def test_bf16_autocast_on_gpu_matches_fp32(tiny_teacher_dir, scene, batch_of):
    frames, _, tms, _ = batch_of(scene, frames=range(2))
    gpu = load_teacher(tiny_teacher_dir, device="cuda")
    assert gpu.dtype == "bfloat16"
    a = gpu.targets(frames, tms, GRID, TargetConfig(input_mode="full", projection=False))
    b = gpu.targets(frames, tms, GRID, TargetConfig(input_mode="full", projection=False))
    ref = load_teacher(tiny_teacher_dir).targets(
        frames, tms, GRID, TargetConfig(input_mode="full", projection=False)
    )
    for x, y, r in zip(a.tokens, b.tokens, ref.tokens, strict=True):
        np.testing.assert_array_equal(x, y)
        if len(x):
            assert (x * r).sum(1).min() > 0.98  # cosine to the fp32 targets
