"""Grounding benchmark: detector calls of the K=25 schedule, and model throughput.

Default (CPU, the `tiny` preset): the 100-frame single-subtask acceptance episode, with the detector
forced to find the object (thresholds 0): `BENCH grounding_detector_calls_per_camera` (target <= 5), and
timings of each tiny model.

`--real` (GPU): Grounding DINO (base config: Swin-B, BERT-base) and SAM2.1 (hiera-large config) with
random weights at their real input sizes, batch 16, bf16: images/s of the detector, of the SAM2 image
model (box prompt) and frames/s of SAM2 video propagation.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("USE_HUB_KERNELS", "0")


def _rate(fn, n_items: int, repeats: int = 3) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n_items / statistics.median(times)


def tiny(threads: int) -> None:
    import torch

    from sam3d.annotate.grounding.detect import load_detector
    from sam3d.annotate.grounding.segment import load_segmenter
    from sam3d.annotate.grounding.step import GroundingConfig, GroundingEpisode, GroundingStep
    from sam3d.annotate.grounding.tiny import build_tiny
    from sam3d.demo.sample import make_episode
    from sam3d.schemas.records import EpisodeSubtasks, Subtask

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        paths = build_tiny(Path(tmp) / "tiny")
        build_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        det, seg = load_detector(paths.detector, device="cpu"), load_segmenter(paths.segmenter, device="cpu")
        load_s = time.perf_counter() - t0
        ep = make_episode(seed=0, n_frames=100, task=0)
        subtasks = EpisodeSubtasks(
            episode_index=0,
            instruction=ep.instruction,
            length=100,
            backend="rules",
            assignment="single",
            subtasks=[Subtask(text="pick up the red cube", target="red cube", start_frame=0, end_frame=99)],
        )
        episode = GroundingEpisode(0, subtasks, ep.frames, list(ep.frames))
        step = GroundingStep(
            det, seg, GroundingConfig(box_threshold=0.0, text_threshold=0.0, redetect_every=25)
        )
        t0 = time.perf_counter()
        res = step.ground(episode)
        step_s = time.perf_counter() - t0
        worst = max(c["detector"] for c in res.calls.per_camera.values())
        covered = all(r.has_target or r.reason for r in res.results) and len(res.results) == 200
        front = ep.frames["observation.images.front"]
        batch = [front[i] for i in range(16)]
        det_ips = _rate(lambda: det.detect(batch, "red cube", box_threshold=0.0, text_threshold=0.0), 16)
        img_ips = _rate(lambda: seg.box_masks(batch, [(20.0, 20.0, 70.0, 60.0)] * 16), 16)
        seed = seg.box_masks([front[0]], [(20.0, 20.0, 70.0, 60.0)])[0].mask

        def propagate():
            tr = seg.open_track(front, 0, 100)
            tr.seed(0, seed)
            for t in range(1, 100):
                tr.step(t)

        vid_fps = _rate(propagate, 100, repeats=1)
    print(f"tiny preset on CPU, {threads} thread(s): build {build_s:.1f} s, load {load_s:.1f} s")
    print(
        f"  detector (Grounding DINO, {sum(p.numel() for p in det.model.parameters()) / 1e6:.2f} M params, 96x128, batch 16): {det_ips:.1f} images/s"
    )
    print(
        f"  SAM2 image (box prompt, {sum(p.numel() for p in seg.video_model.parameters()) / 1e6:.2f} M params, batch 16): {img_ips:.1f} images/s"
    )
    print(f"  SAM2 video propagation (100 frames, 96x128): {vid_fps:.1f} frames/s")
    print(
        f"  grounding step, 100 frames x 2 cameras, K=25: {step_s:.1f} s ({200 / step_s:.1f} camera-frames/s)"
    )
    print(f"BENCH grounding_detector_calls_per_camera={worst} target=<=5 {'PASS' if worst <= 5 else 'FAIL'}")
    print(f"BENCH grounding_frames_with_record={int(covered)} target=>=1 {'PASS' if covered else 'FAIL'}")


def real(batch: int, device: str = "cuda", smoke: bool = False) -> None:
    """Real-size random-weight models, bf16. `smoke` (for checking the script on a CPU) shrinks the inputs:
    Grounding DINO at 320x480, SAM2 at 512 px, 4 video frames; its figures are not the real ones."""
    import torch
    from transformers import (
        GroundingDinoForObjectDetection,
        Sam2Config,
        Sam2Model,
        Sam2VideoConfig,
        Sam2VideoModel,
    )
    from transformers.models.sam2_video.modeling_sam2_video import Sam2VideoInferenceSession

    from sam3d.annotate.grounding.tiny import real_size_configs

    if device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit("--real needs a CUDA GPU (or --device cpu --smoke to check the script)")
    dt = torch.bfloat16
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    gd_hw, sam_px, n_video = ((320, 480), 512, 4) if smoke else ((800, 1333), 1024, 64)

    def timed(fn, n_items, repeats=1 if smoke else 5):
        fn()
        sync()
        times = []
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times.append(time.perf_counter() - t0)
        return n_items / statistics.median(times)

    def ctx():
        stack = torch.autocast(device.split(":")[0], dtype=dt)
        return stack

    # Grounding DINO base: Swin-B (window 12) + BERT-base, at the processor's 800 x 1333 input; SAM2.1
    # hiera-large (the configs `benchmarks/annotate.py --real` runs through the step's wrappers).
    gd_cfg, vision = real_size_configs(sam_px)
    gd = GroundingDinoForObjectDetection(gd_cfg).to(device, dt).eval()
    pixel = torch.randn(batch, 3, *gd_hw, device=device, dtype=dt)
    ids = torch.randint(1000, 2000, (batch, 8), device=device)
    ids[:, 0], ids[:, -1] = 101, 102

    def gd_fwd():
        with torch.inference_mode(), ctx():
            gd(
                pixel_values=pixel,
                input_ids=ids,
                attention_mask=torch.ones_like(ids),
                token_type_ids=torch.zeros_like(ids),
                pixel_mask=torch.ones(batch, *gd_hw, device=device, dtype=torch.long),
            )

    gd_ips = timed(gd_fwd, batch)
    print(
        f"Grounding DINO base config ({sum(p.numel() for p in gd.parameters()) / 1e6:.0f} M params), "
        f"{gd_hw[0]}x{gd_hw[1]}, batch {batch}, bf16, {device}: {gd_ips:.2f} images/s"
    )
    gd = pixel = None  # free the detector before building SAM2
    if device.startswith("cuda"):
        torch.cuda.empty_cache()

    prompt = dict(image_size=sam_px)
    img = Sam2Model(Sam2Config(vision_config=vision, prompt_encoder_config=prompt)).to(device, dt).eval()
    pixel = torch.randn(batch, 3, sam_px, sam_px, device=device, dtype=dt)
    boxes = torch.tensor([[[100.0, 100.0, 400.0, 400.0]]] * batch, device=device)

    def box_prompt():
        with torch.inference_mode(), ctx():
            img(pixel_values=pixel, input_boxes=boxes, multimask_output=False)

    img_ips = timed(box_prompt, batch)
    print(
        f"SAM2.1 hiera-large config ({sum(p.numel() for p in img.parameters()) / 1e6:.0f} M params), "
        f"{sam_px} px, box prompt, batch {batch}, bf16, {device}: {img_ips:.2f} images/s"
    )
    img = None
    vcfg = Sam2VideoConfig(
        vision_config=vision,
        prompt_encoder_config=prompt,
        image_size=sam_px,
        memory_attention_rope_feat_sizes=[sam_px // 16] * 2,
    )
    sv = Sam2VideoModel(vcfg).to(device, dt).eval()

    def enc():
        with torch.inference_mode(), ctx():
            sv.get_image_features(pixel)

    enc_ips = timed(enc, batch)
    print(
        f"SAM2.1 hiera-large video model, image encoder, batch {batch}, bf16, {device}: {enc_ips:.2f} images/s"
    )
    session = Sam2VideoInferenceSession(
        video=torch.randn(n_video, 3, sam_px, sam_px, dtype=dt),
        video_height=480,
        video_width=640,
        inference_device=device,
        inference_state_device=device,
        video_storage_device="cpu",
        dtype=dt,
    )
    mask = torch.zeros(1, 1, sam_px, sam_px, device=device, dtype=dt)
    mask[..., sam_px // 4 : sam_px // 2, sam_px // 4 : sam_px // 2] = 1
    session.add_mask_inputs(session.obj_id_to_idx(1), 0, mask)
    session.obj_with_new_inputs = [1]
    with torch.inference_mode(), ctx():
        sv(inference_session=session, frame_idx=0)
        sync()
        t0 = time.perf_counter()
        for t in range(1, n_video):
            sv(inference_session=session, frame_idx=t)
        sync()
    fps = (n_video - 1) / (time.perf_counter() - t0)
    print(f"SAM2.1 hiera-large video propagation, 1 object, bf16, {device}: {fps:.2f} frames/s")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--real", action="store_true", help="real-size random-weight models on a CUDA GPU")
    p.add_argument("--batch", type=int, default=16, help="batch size of the --real throughput runs")
    p.add_argument("--device", default="cuda", help="device of the --real runs")
    p.add_argument(
        "--smoke", action="store_true", help="--real at reduced input sizes, to check the script on CPU"
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads for the tiny run")
    a = p.parse_args()
    if a.real:
        real(a.batch, a.device, a.smoke)
    else:
        tiny(a.threads)
