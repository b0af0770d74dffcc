"""Real sizes through the real code paths, on a CPU: annotate, one training step, export, reload, lerobot-eval.

Every model is the real architecture at its real size with random weights, saved and loaded back through the
project's own loading code; each part runs the entry point a user runs:

- `annotate`: `sam3d annotate` (subprocess) with Grounding DINO base (Swin-B + BERT-base, 800 x 1333 input),
  SAM2.1 hiera-large (1024 px video model) and the SAM 3D DINOv2 ViT-L/14-reg4 teacher (518 px, D_T 1024) on
  a LeRobot v3 dataset written by lerobot: 2 episodes x 8 frames, two 256 px cameras. Then `sam3d verify`,
  which must exit 0. Prints seconds per camera-frame per stage.
- `train`: one pi0_align forward + backward at pi0's real size (Gemma 2B + Gemma 300M expert + SigLIP
  So400m; 4.03 B parameters as lerobot builds it, 3.61 B of them bf16) with lerobot's bf16 weights
  (`dtype=bfloat16`), gradient checkpointing, batch 1, three camera slots (the third empty, as `pi0_libero`),
  on a store with D_T = 1024; no optimiser (its fp32 state would not fit in 24 GB). Asserts the layer-12
  capture (`B x 768 x 2048` image tokens before the gather), a finite alignment loss, and that the alignment
  loss's gradients reach the vision tower and not the Gemma layers above 12. The weights are saved as a
  lerobot-train checkpoint (`sam3d train`'s layout). The arithmetic (`--compute`): bf16 autocast on a GPU;
  on a CPU the bf16 weights and their gradients stay bf16 but each module computes with a transient fp32 copy
  (`fp32_compute`), since this CPU has no bf16 arithmetic (AVX2 only: its bf16 matmul runs at 1/85 of fp32).
- `export`: `sam3d export` (subprocess) of that checkpoint.
- `reload`: a fresh process that imports no project module (checked as tests/train/test_train_cli.py
  checks the training process) loads the export with plain `PI0Policy.from_pretrained`, its processors with
  lerobot's `make_pre_post_processors`, and `select_action` must return a 7-D action.
- `eval`: lerobot's own `lerobot-eval --policy.path=EXPORT --env.type=libero` (subprocess, CPU), 1 episode of
  libero_spatial task 0, a few steps, batch 1.

Each part runs in its own process (so its peak RSS is its own) and prints one line
`BENCH real_size_<part>_ran=1 target=>=1 PASS|FAIL  <seconds> s, peak RSS <GB> GB, ...`.
Expected wall time on this 2-core CPU (measured, `--device cpu`, one invocation): 33 min in all; annotate
19 min, train 7 min (build 2.5 min, forward 38 s, backward 123 s), export 0.5 min, reload 3 min, eval 4 min.
Peak RSS (GiB): annotate 8.5, train 17.8, export 9.1, reload 22.8, eval 22.7 (the reload and eval build
pi0 in fp32, 16 GB, then read the 8.9 GB export whole): it needs a 24 GB machine. On one GPU
(`--device cuda`) an estimated 10 minutes, not measured yet.
`--part` runs one or several parts (comma-separated;
later parts reuse the earlier parts' outputs under `--work`).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # tests/fixtures: the store writer for the train part's targets

PARTS = ("annotate", "train", "export", "reload", "eval")
IMAGE, IMAGE2 = "observation.images.image", "observation.images.image2"  # lerobot's LIBERO camera keys
TASK = "put the black bowl on the plate"
GEMMA_VOCAB = 257_152  # the local tokenizer's ids must stay inside Gemma's embedding table


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def peak_rss_gb() -> float:
    """Peak RSS of this process or of any child it waited for (ru_maxrss is in KiB on Linux)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 2**20


def sh(cmd: list[str], cwd: Path | None = None, env: dict | None = None, tail: int = 25) -> str:
    """Run `cmd`, streaming nothing; raise with its last lines when it fails. Returns its output."""
    log("$ " + " ".join(cmd))
    proc = subprocess.run(
        cmd,
        cwd=cwd,
        env=env or os.environ.copy(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    if proc.returncode != 0:
        last = "\n".join(proc.stdout.splitlines()[-tail:])
        raise RuntimeError(f"{cmd[0]} {cmd[1] if len(cmd) > 1 else ''} exited {proc.returncode}:\n{last}")
    return proc.stdout


def bin_path(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


# ---- inputs: a LIBERO-shaped LeRobot v3 dataset (two 256 px cameras, state 8, action 7), written by lerobot


def episodes(n_episodes: int, n_frames: int):
    import dataclasses

    import numpy as np

    from sam3d.demo.sample import make_episode

    out = []
    for i in range(n_episodes):
        ep = make_episode(seed=i, n_frames=n_frames, cameras={IMAGE: (256, 256), IMAGE2: (256, 256)})
        t = ep.length
        state = np.concatenate([ep.state, np.zeros((t, 4), np.float32)], axis=1)  # 8, as LIBERO's
        action = np.concatenate([ep.action[:, :3], np.zeros((t, 3), np.float32), ep.action[:, 3:]], axis=1)
        out.append(dataclasses.replace(ep, state=state, action=action))
    return out


def write_dataset(root: Path, eps) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {
        k: {"dtype": "video", "shape": (256, 256, 3), "names": ["height", "width", "channels"]}
        for k in (IMAGE, IMAGE2)
    }
    feats["observation.state"] = {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]}
    feats["action"] = {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]}
    ds = LeRobotDataset.create(
        repo_id="sam3d/real-size", fps=eps[0].fps, features=feats, root=root, robot_type="panda",
        video_backend="pyav", use_videos=True,
    )  # fmt: skip
    for ep in eps:
        for t in range(ep.length):
            ds.add_frame(
                {IMAGE: ep.frames[IMAGE][t], IMAGE2: ep.frames[IMAGE2][t], "observation.state": ep.state[t],
                 "action": ep.action[t], "task": ep.instruction}
            )  # fmt: skip
        ds.save_episode()
    ds.finalize()


def prepare_inputs(work: Path, n_episodes: int, n_frames: int) -> tuple[Path, list]:
    eps = episodes(n_episodes, n_frames)
    root = work / "dataset"
    if not (root / "meta" / "info.json").is_file():
        shutil.rmtree(root, ignore_errors=True)
        write_dataset(root, eps)
    return root, eps


# ---- annotate: real-size Grounding DINO base, SAM2.1 hiera-large, ViT-L/14-reg4 teacher, through `sam3d annotate`


def write_real_detector(folder: Path) -> None:
    """Grounding DINO base (Swin-B window 12 + BERT-base, the hub's grounding-dino-base sizes), random weights,
    its processor at the real 800 x 1333 input; a small local WordPiece vocabulary stands in for BERT's."""
    import torch
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
    )

    from sam3d.annotate.grounding.tiny import _tiny_vocab

    config = GroundingDinoConfig(
        backbone_config=dict(
            model_type="swin", embed_dim=128, depths=[2, 2, 18, 2], num_heads=[4, 8, 16, 32], window_size=12,
            image_size=384, out_indices=[2, 3, 4], out_features=["stage2", "stage3", "stage4"],
        ),
    )  # fmt: skip
    torch.manual_seed(0)
    model = GroundingDinoForObjectDetection(config).eval()
    processor = GroundingDinoProcessor(
        image_processor=GroundingDinoImageProcessor(), tokenizer=BertTokenizer(vocab=_tiny_vocab())
    )
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    log(f"Grounding DINO base: {sum(p.numel() for p in model.parameters()) / 1e6:.0f} M parameters")


def write_real_segmenter(folder: Path) -> None:
    """SAM2.1 hiera-large video model (the hub's sam2.1-hiera-large sizes), random weights, 1024 px."""
    import torch
    from transformers import Sam2ImageProcessor, Sam2VideoConfig, Sam2VideoModel, Sam2VideoProcessor
    from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor

    px = 1024
    vision = dict(
        backbone_config=dict(
            model_type="sam2_hiera_det_model", hidden_size=144, num_attention_heads=2, image_size=[px, px],
            blocks_per_stage=[2, 6, 36, 4], embed_dim_per_stage=[144, 288, 576, 1152],
            num_attention_heads_per_stage=[2, 4, 8, 16], window_size_per_stage=[8, 4, 16, 8],
            global_attention_blocks=[23, 33, 43], window_positional_embedding_background_size=[7, 7],
        ),
        backbone_channel_list=[1152, 576, 288, 144],
        backbone_feature_sizes=[[px // 4] * 2, [px // 8] * 2, [px // 16] * 2],
    )  # fmt: skip
    torch.manual_seed(0)
    model = Sam2VideoModel(Sam2VideoConfig(vision_config=vision)).eval()
    model.save_pretrained(folder)
    processor = Sam2VideoProcessor(
        image_processor=Sam2ImageProcessor(), video_processor=Sam2VideoVideoProcessor()
    )
    processor.save_pretrained(folder)
    log(f"SAM2.1 hiera-large video: {sum(p.numel() for p in model.parameters()) / 1e6:.0f} M parameters")


def part_annotate(work: Path, args) -> str:
    dataset, _ = prepare_inputs(work, args.episodes, args.frames)
    models = work / "models"
    det, seg, teacher = (
        models / "grounding-dino-base-random",
        models / "sam2.1-hiera-large-random",
        models / "teacher-vitl",
    )
    for folder, write in ((det, write_real_detector), (seg, write_real_segmenter)):
        if not (folder / "model.safetensors").is_file():
            shutil.rmtree(folder, ignore_errors=True)
            write(folder)
    if not teacher.is_dir():
        sh([bin_path("sam3d"), "teacher", "init", "--preset", "vit-l", "--out", str(teacher)])
    store = work / "store"
    shutil.rmtree(store, ignore_errors=True)
    t = time.perf_counter()
    sh(
        [
            bin_path("sam3d"), "annotate", str(dataset), "--out", str(store), "--detector", str(det),
            "--segmenter", str(seg), "--teacher", str(teacher), "--device", args.device, "--no-progress",
            # Random weights score every box near 0.5: threshold 0 keeps the best box, so SAM2 and the
            # teacher's object tokens run on every frame as with real weights.
            "--box-threshold", "0", "--text-threshold", "0", "--batch-size", str(args.batch_size),
        ]
    )  # fmt: skip
    wall = time.perf_counter() - t
    code = subprocess.run(
        [bin_path("sam3d"), "verify", str(store)], capture_output=True, text=True
    ).returncode
    summary = json.loads((store / "annotate_summary.json").read_text())
    cf = summary["camera_frames"]
    per = {k: v / cf for k, v in summary["seconds"].items() if k != "wall" and v > 0}
    log("annotate: " + json.dumps(summary["calls"]) + f", {summary['object_tokens']} object tokens")
    if code != 0:
        raise RuntimeError(f"sam3d verify {store} exited {code}")
    manifest = json.loads((store / "manifest.json").read_text())
    if manifest["teacher"]["dim"] != 1024:
        raise RuntimeError(f"teacher D_T {manifest['teacher']['dim']}, expected 1024")
    stages = ", ".join(f"{k} {v:.2f}" for k, v in per.items())
    return f"{wall:.0f} s for {cf} camera-frames; s per camera-frame: {stages}; verify exit 0"


# ---- train: one real-size pi0_align forward + backward, saved in sam3d train's checkpoint layout


def write_tokenizer(folder: Path, texts: list[str]) -> Path:
    from sam3d.train.tiny import make_tiny_tokenizer

    if not (folder / "tokenizer.json").is_file():
        make_tiny_tokenizer(texts, vocab_size=GEMMA_VOCAB).save_pretrained(folder)
    return folder


def train_setup(work: Path, args, **policy_overrides):
    """The pi0_libero preset's policy config on a D_T = 1024 store of the dataset, and its processors."""
    from fixtures.store import write_sample_store  # the fixture writer: a store with object tokens
    from sam3d.train import presets
    from sam3d.train.policy.processor_pi0_align import make_pi0_align_pre_post_processors
    from sam3d.train.run_setup import build_policy_config
    from sam3d.train.store_checks import check_store, open_dataset_meta, open_store

    dataset, eps = prepare_inputs(work, args.episodes, args.frames)
    store_root = work / "train_store"
    if not (store_root / "manifest.json").is_file():
        shutil.rmtree(store_root, ignore_errors=True)
        write_sample_store(store_root, dataset, eps, dim=1024, cameras=[IMAGE, IMAGE2])
    tok = write_tokenizer(work / "tokenizer", [e.instruction for e in eps])
    run = work / "run"
    shutil.rmtree(run, ignore_errors=True)
    cfg = presets.preset(
        "pi0_libero", cache=str(store_root), out=str(run), init=None, batch_size=1, tokenizer_name=str(tok)
    )
    store = open_store(cfg.cache)
    ds_meta = open_dataset_meta(store)
    policy_cfg = build_policy_config(cfg, store.manifest, ds_meta, run)
    policy_cfg.dtype = "bfloat16"  # lerobot's bf16 weights (vision tower and norms kept fp32)
    policy_cfg.device = args.device
    for k, v in policy_overrides.items():
        setattr(policy_cfg, k, v)
    check_store(store.manifest, policy_cfg, ds_meta, store)
    pre, post = make_pi0_align_pre_post_processors(policy_cfg, ds_meta.stats)
    return cfg, policy_cfg, store, ds_meta, pre, post


def fp32_compute(model) -> list[tuple]:
    """Keep `model`'s bf16 weights (and their gradients) in bf16, but compute in float32, by parametrizing
    every bf16 parameter as `w.float()`: each forward (and each checkpoint recompute) makes a transient fp32
    copy of one module's weights, and autograd sends the gradient back to the bf16 original. For a CPU
    without bf16 arithmetic (no AVX512-BF16/AMX: this one's bf16 matmul runs at 1/85 of its fp32 speed).
    lerobot's pi0 casts activations to `weight.dtype`, so the whole pass runs in float32. Returns what
    `remove_fp32_compute` undoes before the weights are saved."""
    import torch
    import torch.nn as nn
    from torch.nn.utils import parametrize

    class Upcast(nn.Module):  # the parametrization: float32 copies of the bf16 weights
        def forward(self, w):
            return w.float()

    done = []
    for module in list(model.modules()):
        for name, param in list(module.named_parameters(recurse=False)):
            if param.dtype == torch.bfloat16:
                parametrize.register_parametrization(module, name, Upcast(), unsafe=True)
                done.append((module, name))
    return done


def weight_of(module, name: str = "weight"):
    """The parameter itself (the bf16 original when `fp32_compute` parametrized it, not its fp32 copy)."""
    from torch.nn.utils import parametrize

    if parametrize.is_parametrized(module, name):
        return getattr(module.parametrizations, name).original
    return getattr(module, name)


def remove_fp32_compute(done: list[tuple]) -> None:
    from torch.nn.utils import parametrize

    for module, name in done:
        parametrize.remove_parametrizations(module, name, leave_parametrized=False)


def part_train(work: Path, args) -> str:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.train import checkpoint as ckpt_io
    from sam3d.train.join import TargetJoin
    from sam3d.train.policy.modeling_pi0_align import PI0AlignPolicy
    from sam3d.train.store_checks import dataset_root

    overrides = {}
    if args.debug_tiny:  # the same code on a tiny pi0 of 13 layers, to check the script in seconds
        from sam3d.train.tiny import TinyPi0Spec

        overrides = {"tiny": TinyPi0Spec(depth=13, vocab_size=1024)}
    cfg, policy_cfg, store, ds_meta, pre, post = train_setup(work, args, **overrides)
    t0 = time.perf_counter()
    policy = PI0AlignPolicy(policy_cfg)
    t_build = time.perf_counter() - t0
    n_params = sum(p.numel() for p in policy.parameters())
    n_bf16 = sum(p.numel() for p in policy.parameters() if p.dtype == torch.bfloat16)
    log(
        f"pi0_align: {n_params / 1e9:.2f} B parameters ({n_bf16 / 1e9:.2f} B bf16), built in {t_build:.0f} s, "
        f"peak RSS {peak_rss_gb():.1f} GB"
    )
    compute = args.compute or ("fp32" if args.device == "cpu" else "bf16")
    upcast = fp32_compute(policy) if compute == "fp32" else []
    lm = policy.language_model
    m = policy_cfg.align_layer
    width = lm.config.hidden_size
    assert args.debug_tiny or (len(lm.layers), width, m) == (18, 2048, 12), (len(lm.layers), width, m)

    fps = ds_meta.fps
    dataset = LeRobotDataset(
        ds_meta.repo_id, root=dataset_root(store.root, store.manifest), video_backend="pyav",
        delta_timestamps={"action": [i / fps for i in policy_cfg.action_delta_indices]},
    )  # fmt: skip
    join = TargetJoin(store, ds_meta.has_language_columns)
    frame = next(i for i in range(len(dataset)) if join([dataset[i]])["observation.align.mask"].any())
    batch = pre(join([dataset[frame]]))

    # What the hook captured: the same tensor our own pre-hook on layer 13's input norm sees first.
    seen: dict[str, torch.Tensor] = {}
    probe = lm.layers[m].input_layernorm.register_forward_pre_hook(
        lambda _mod, a: seen.setdefault("layer", a[0])
    )
    align_loss = policy.align_loss

    def spy(hidden, b):
        seen["hidden"] = hidden
        seen["align"] = align_loss(hidden, b)
        return seen["align"]

    policy.align_loss = spy
    policy.train()
    t1 = time.perf_counter()
    with torch.autocast(torch.device(args.device).type, dtype=torch.bfloat16, enabled=compute == "bf16"):
        loss, info = policy(batch)
    t_fwd = time.perf_counter() - t1
    probe.remove()
    hidden, align = seen["hidden"], seen["align"]
    n_img = 3 * policy_cfg.tokens_per_camera
    assert hidden is seen["layer"], "the alignment read another tensor than layer 12's output"
    image_tokens = hidden[:, :n_img]
    assert tuple(image_tokens.shape) == (1, 768, width), tuple(hidden.shape)
    assert hidden.shape[1] == n_img + policy_cfg.tokenizer_max_length, tuple(hidden.shape)
    assert torch.isfinite(align) and float(align.detach()) > 0, float(align.detach())
    assert torch.isfinite(loss), float(loss)

    # The alignment loss alone: its gradient reaches the vision tower's first weights and Gemma layer 12,
    # and nothing above layer 12 (layers[12:] 0-based, the final norm).
    vision = policy.model.paligemma_with_expert.paligemma.model.vision_tower
    patch = weight_of(vision.vision_model.embeddings.patch_embedding)
    layer12 = weight_of(lm.layers[m - 1].mlp.down_proj)
    above = [p for layer in lm.layers[m:] for p in layer.parameters()] + list(lm.norm.parameters())
    grads = torch.autograd.grad(align, [patch, layer12, *above], retain_graph=True, allow_unused=True)
    assert grads[0] is not None and float(grads[0].abs().sum()) > 0, (
        "no alignment gradient in the vision tower"
    )
    assert grads[1] is not None and float(grads[1].abs().sum()) > 0, "no alignment gradient in layer 12"
    leaked = [i for i, g in enumerate(grads[2:]) if g is not None and float(g.abs().sum()) > 0]
    assert not leaked, f"the alignment gradient reached {len(leaked)} parameters above layer 12"
    del grads
    t2 = time.perf_counter()
    loss.backward()  # the training step's backward (flow + alpha * align), no optimiser
    t_bwd = time.perf_counter() - t2
    with_grad = sum(p.numel() for p in policy.parameters() if p.grad is not None)
    assert patch.grad is not None and weight_of(policy.align_projector[1]).grad is not None
    log(
        f"forward {t_fwd:.0f} s, backward {t_bwd:.0f} s; flow {info['flow_loss']:.4f}, align {info['align_loss']:.4f}; "
        f"hidden {tuple(hidden.shape)}; gradients on {with_grad / 1e9:.2f} B parameters; "
        f"peak RSS {peak_rss_gb():.1f} GB"
    )
    policy.zero_grad(set_to_none=True)
    remove_fp32_compute(upcast)  # the bf16 parameters themselves again, as lerobot saves them
    policy.align_loss = align_loss
    del policy.align_loss  # back to the class's method before saving

    # Saved as `sam3d train` saves a checkpoint (lerobot-train's layout), so `sam3d export` reads it as is.
    t3 = time.perf_counter()
    ckpt_io.begin_checkpoint(Path(cfg.out), 1)
    ckpt_io.save_checkpoint(
        Path(cfg.out), 1, policy=policy, optimizer=None, scheduler=None, preprocessor=pre, postprocessor=post,
        data_state={"step": 1, "micro_batches": 1, "epoch": 0, "batch_in_epoch": 1, "world_size": 1},
        train_config=cfg.to_dict(),
    )  # fmt: skip
    log(f"checkpoint saved in {time.perf_counter() - t3:.0f} s")
    return (
        f"forward {t_fwd:.0f} s + backward {t_bwd:.0f} s (build {t_build:.0f} s), {n_params / 1e9:.2f} B params "
        f"({n_bf16 / 1e9:.2f} B bf16), {compute} compute, "
        f"hook {tuple(image_tokens.shape)} image tokens, align loss {float(align.detach()):.3f} finite, "
        "grads reach vision, none above layer 12"
    )


# ---- export, reload (no project code in that process), lerobot-eval


def part_export(work: Path, args) -> str:
    out = work / "export"
    shutil.rmtree(out, ignore_errors=True)
    sh([bin_path("sam3d"), "export", str(work / "run"), "--out", str(out)])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["type"] == "pi0" and cfg["paligemma_variant"] == args.paligemma, cfg["type"]
    size = (out / "model.safetensors").stat().st_size / 1e9
    return f"type pi0, {size:.1f} GB model.safetensors"


RELOAD = r"""
import json, sys, time
from pathlib import Path
import torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0 import PI0Policy

export, root, out, device, debug_tiny, dtype = sys.argv[1:7]
t = time.perf_counter()
config = PreTrainedConfig.from_pretrained(export)
config.device = device
config.dtype = dtype  # lerobot's own field: float32 on a CPU without bf16 arithmetic (the bf16 weights upcast)
if debug_tiny == "1":  # --debug-tiny only: a tiny export needs lerobot's sizes patched (project code)
    from sam3d.train.tiny import tiny_pi0, tiny_spec_of
    with tiny_pi0(tiny_spec_of(export)):
        policy = PI0Policy.from_pretrained(export, config=config)
else:
    policy = PI0Policy.from_pretrained(export, config=config)
t_load = time.perf_counter() - t
pre, post = make_pre_post_processors(
    policy.config, pretrained_path=export, preprocessor_overrides={"device_processor": {"device": device}}
)
g = torch.Generator().manual_seed(0)
obs = {
    "observation.images.image": torch.rand(3, 256, 256, generator=g),
    "observation.images.image2": torch.rand(3, 256, 256, generator=g),
    "observation.state": torch.randn(8, generator=g),
    "task": "put the black bowl on the plate",
}
t = time.perf_counter()
with torch.inference_mode():
    action = post(policy.select_action(pre(obs)))
t_act = time.perf_counter() - t
# Modules with code loaded from a file (as tests/train/test_train_cli.py lists them); none may be ours.
loaded = {n: getattr(m, "__file__", None) for n, m in sys.modules.items() if getattr(m, "__file__", None)}
ours = sorted(n for n, f in loaded.items() if n == "sam3d" or n.startswith("sam3d.")
              or (f.startswith(root) and not f.startswith(root + "/.venv/")))
json.dump({"shape": list(action.shape), "finite": bool(torch.isfinite(action).all()), "ours": ours,
           "load_s": t_load, "action_s": t_act, "n_modules": len(loaded),
           "dtype": str(next(policy.parameters()).dtype)}, open(out, "w"))
"""


def policy_dtype(args) -> str:
    """lerobot's `dtype` for the reload and eval processes: the export's bf16 weights, computed in float32 on a
    CPU (`--compute`)."""
    compute = args.compute or ("fp32" if args.device == "cpu" else "bf16")
    return "float32" if compute == "fp32" else "bfloat16"


def clean_env() -> dict:
    """The environment of a process that must see nothing of the project (no PYTHONPATH)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSTARTUP")}
    return env | {"HF_HUB_OFFLINE": "1"}


def part_reload(work: Path, args) -> str:
    out = work / "reload.json"
    out.unlink(missing_ok=True)
    with tempfile.TemporaryDirectory() as cwd:  # outside the repository: '' on sys.path holds nothing of ours
        cmd = [sys.executable, "-c", RELOAD, str(work / "export"), str(ROOT), str(out), args.device]
        sh([*cmd, str(int(args.debug_tiny)), policy_dtype(args)], cwd=Path(cwd), env=clean_env())
    r = json.loads(out.read_text())
    assert args.debug_tiny or not r["ours"], f"the reload process imported project modules: {r['ours'][:5]}"
    assert r["shape"] == [1, 7] and r["finite"], r
    return (
        f"plain PI0Policy.from_pretrained {r['load_s']:.0f} s ({r['dtype']}), select_action {r['action_s']:.0f} s "
        f"-> {r['shape'][-1]}-D action; {r['n_modules']} modules loaded, "
        + (f"project modules: {r['ours']}" if r["ours"] else "none of the project's")
    )


# lerobot-eval's own `main`, after pointing hf-libero at the asset wheels' folder (offline it would try the
# hub: hf-libero ships no meshes) and LIBERO at its config file; nothing of the project is imported.
EVAL = r"""
import contextlib, sys
import libero.libero as libero_root
libero_root._assets_path_cache = sys.argv.pop(1)
debug_tiny = sys.argv.pop(1) == "1"
from lerobot.scripts.lerobot_eval import main
sys.argv[0] = "lerobot-eval"
patch = contextlib.nullcontext()
if debug_tiny:  # --debug-tiny only: a tiny export needs lerobot's sizes patched (project code)
    from sam3d.train.tiny import tiny_pi0, tiny_spec_of
    patch = tiny_pi0(tiny_spec_of(next(a for a in sys.argv if a.startswith("--policy.path=")).split("=", 1)[1]))
with patch:
    sys.exit(main())
"""


def eval_command(
    export: Path, out: Path, steps: int, device: str = "cpu", dtype: str = "float32"
) -> list[str]:
    return [
        f"--policy.path={export}", "--env.type=libero", "--env.task=libero_spatial", "--env.task_ids=[0]",
        f"--env.episode_length={steps}", "--env.observation_height=256", "--env.observation_width=256",
        "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false", f"--policy.device={device}",
        f"--policy.dtype={dtype}",
        f"--output_dir={out}",
    ]  # fmt: skip


def run_lerobot_eval(
    export: Path, out: Path, steps: int, device: str = "cpu", debug_tiny: bool = False, dtype: str = "float32"
) -> str:
    from sam3d.train.eval.libero_setup import prepare_libero

    assets = prepare_libero()  # writes LIBERO's config.yaml; sets LIBERO_CONFIG_PATH and MUJOCO_GL here
    shutil.rmtree(out, ignore_errors=True)
    env = clean_env() | {k: os.environ[k] for k in ("LIBERO_CONFIG_PATH", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    with tempfile.TemporaryDirectory() as cwd:
        cmd = [
            sys.executable,
            "-c",
            EVAL,
            str(assets),
            str(int(debug_tiny)),
            *eval_command(export, out, steps, device, dtype),
        ]
        text = sh(cmd, cwd=Path(cwd), env=env)
    log("lerobot-eval " + " ".join(eval_command(export, out, steps, device, dtype)))
    log("\n".join(text.splitlines()[-8:]))
    info = json.loads((out / "eval_info.json").read_text())
    return json.dumps(info.get("overall", info))[:300]


def part_eval(work: Path, args) -> str:
    overall = run_lerobot_eval(
        work / "export", work / "eval", args.eval_steps, args.device, args.debug_tiny, policy_dtype(args)
    )
    return f"lerobot-eval libero_spatial task 0, 1 episode x {args.eval_steps} steps: {overall}"


FUNCS = {
    "annotate": part_annotate,
    "train": part_train,
    "export": part_export,
    "reload": part_reload,
    "eval": part_eval,
}


def run_part(name: str, work: Path, args) -> None:
    """One part in this process: its BENCH line (time, this process tree's peak RSS)."""
    import torch

    torch.set_num_threads(args.threads)
    t = time.perf_counter()
    try:
        detail, ok = FUNCS[name](work, args), True
    except Exception as e:  # the BENCH line says FAIL with the reason; the exit code too
        detail, ok = f"{type(e).__name__}: {str(e)[-1500:]}", False
    wall = time.perf_counter() - t
    print(
        f"BENCH real_size_{name}_ran={int(ok)} target=>=1 {'PASS' if ok else 'FAIL'}  "
        f"{wall:.0f} s, peak RSS {peak_rss_gb():.1f} GB; {detail}",
        flush=True,
    )
    sys.exit(0 if ok else 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--part", default="all", help=f"comma-separated parts of {', '.join(PARTS)}, or all")
    p.add_argument("--work", type=Path, default=None, help="working folder (default: a temporary one)")
    p.add_argument("--keep", action="store_true", help="keep the working folder (6.6 GB checkpoint + export)")
    p.add_argument("--device", default="cpu", help="device of every part (cpu, cuda)")
    p.add_argument("--episodes", type=int, default=2, help="episodes of the dataset")
    p.add_argument("--frames", type=int, default=8, help="frames per episode")
    p.add_argument("--batch-size", type=int, default=4, help="annotate: frames per model forward")
    p.add_argument("--eval-steps", type=int, default=10, help="lerobot-eval: env steps of the episode")
    p.add_argument("--threads", type=int, default=2, help="torch threads (the machine has 2 cores)")
    p.add_argument(
        "--compute", choices=("fp32", "bf16"), default=None,
        help="train/reload/eval arithmetic over the bf16 weights (default: fp32 on cpu, which has no bf16 "
        "arithmetic here, bf16 elsewhere)",
    )  # fmt: skip
    p.add_argument("--paligemma", default="gemma_2b", help=argparse.SUPPRESS)
    p.add_argument("--debug-tiny", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    parts = PARTS if args.part == "all" else tuple(args.part.split(","))
    if unknown := [x for x in parts if x not in PARTS]:
        p.error(f"unknown part(s) {unknown}; choose from {PARTS}")
    if args.inner:
        run_part(parts[0], args.work, args)
    work = args.work or Path(tempfile.mkdtemp(prefix="sam3d-real-size-"))
    work.mkdir(parents=True, exist_ok=True)
    log(f"working folder {work}")
    t = time.perf_counter()
    failed = []
    argv, it = [], iter(sys.argv[1:])  # every option but --part / --work goes to each part's process
    for a in it:
        if a in ("--part", "--work"):
            next(it, None)
        elif not a.startswith(("--part=", "--work=")):
            argv.append(a)
    for name in parts:
        code = subprocess.run(
            [sys.executable, __file__, "--inner", "--part", name, "--work", str(work), *argv]
        ).returncode
        if code != 0:
            failed.append(name)
            if name in ("train", "export"):  # what follows reads their outputs
                break
    log(f"real_size: {time.perf_counter() - t:.0f} s wall for {', '.join(parts)}")
    if not args.keep and args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
