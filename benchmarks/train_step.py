"""Training-step benchmarks of `sam3d train` (CPU here; no GPU was available for the real-size figures).

- `align_step_ratio`: wall time of one aligned training step (forward, backward, AdamW) over that of plain
  lerobot pi0 with the same weights and batch. The pi0 is tiny but in pi0's proportions (`sam3d.train.tiny.
  BENCH_SPEC`: every width 1/8 of pi0's, a third of its depth, MLP 8x/4x, 2 cameras x 256 image tokens at
  224 px, 48 language tokens, a 50-step action chunk, projector 256 -> 256 -> 128 like 2048 -> 2048 -> 1024).
  Object masks cover 15 % of the image tokens (`--mask-fraction`). Steps alternate plain / aligned after
  warm-up, and the ratio is of the medians, so load from other processes hits both alike.
- `cache_join_ratio`: the time to produce a batch (lerobot's video decode of every sample + collation) with
  the store's targets joined over the same batch without them, on a LeRobot v3 dataset written by lerobot
  and a store with D_T = 1024 fp16 object tokens. Both collate the same decoded samples (decoding is timed
  once per batch: its run-to-run variance is far larger than the join), medians over batches. The store is
  read as training reads it (`sam3d.train.join.CheckedStoreReader`: plain reads, each pack's identity
  checked before its read).
- On stderr: the store verification `sam3d train` runs before step 1 (sha256 of every file, GB/s), on that
  store and on one 256 MB file (`--hash-mb`).

Details go to stderr; stdout holds exactly the two BENCH lines.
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
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # tests/fixtures: the fixture writers

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def align_step_ratio(steps: int, warmup: int, batch: int, mask_fraction: float) -> float:
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0 import PI0Config, PI0Policy

    from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
    from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS, PI0AlignPolicy
    from sam3d.train.tiny import BENCH_SPEC, tiny_pi0

    spec = BENCH_SPEC
    cfg = PI0AlignConfig(
        device="cpu",
        tiny=spec,
        align_layer=4,
        teacher_dim=spec.width // 2,
        projector_hidden_dim=spec.width,
        align_cameras=[FRONT, WRIST],
    )  # chunk 50, state/action padded to 32, 224 px, 48 tokens: pi0's defaults
    cfg.input_features = {
        FRONT: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        WRIST: PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    torch.manual_seed(0)
    aligned = PI0AlignPolicy(cfg).train()
    plain_cfg = PI0Config(**{k: getattr(cfg, k) for k in PI0Config.__dataclass_fields__ if k != "type"})
    with tiny_pi0(spec):
        plain = PI0Policy(plain_cfg).train()
    plain.load_state_dict(
        {k: v for k, v in aligned.state_dict().items() if not k.startswith("align_projector")}
    )
    n_params = sum(p.numel() for p in plain.parameters())
    log(
        f"bench pi0: {n_params / 1e6:.1f} M parameters (pi0: 3500 M), projector "
        f"{sum(p.numel() for p in aligned.align_projector.parameters()) / 1e6:.2f} M"
    )

    g = torch.Generator().manual_seed(0)
    data = {
        FRONT: torch.rand(batch, 3, 224, 224, generator=g),
        WRIST: torch.rand(batch, 3, 224, 224, generator=g),
        "observation.state": torch.randn(batch, 8, generator=g),
        "action": torch.randn(batch, cfg.chunk_size, 7, generator=g),
        "observation.language.tokens": torch.randint(4, 500, (batch, 48), generator=g),
        "observation.language.attention_mask": torch.ones(batch, 48, dtype=torch.bool),
    }
    mask = torch.rand(batch, 2, cfg.tokens_per_camera, generator=g) < mask_fraction
    targets = {ALIGN_MASK: mask, ALIGN_TOKENS: torch.randn(int(mask.sum()), cfg.teacher_dim, generator=g)}
    opts = {p: torch.optim.AdamW(p.parameters(), lr=1e-5) for p in (plain, aligned)}

    def step(policy, batch_dict) -> float:
        t = time.perf_counter()
        loss, _ = policy(batch_dict)
        loss.backward()
        opts[policy].step()
        opts[policy].zero_grad(set_to_none=True)
        return time.perf_counter() - t

    times = {"plain": [], "aligned": []}
    for i in range(warmup + steps):
        tp = step(plain, data)
        ta = step(aligned, data | targets)
        if i >= warmup:
            times["plain"].append(tp)
            times["aligned"].append(ta)
    mp, ma = statistics.median(times["plain"]), statistics.median(times["aligned"])
    log(f"step time (batch {batch}, median of {steps}): plain {mp * 1e3:.0f} ms, aligned {ma * 1e3:.0f} ms")
    return ma / mp


def cache_join_ratio(batches: int, batch: int) -> float:
    import numpy as np

    from fixtures.store import write_sample_store  # fixture writers only
    from sam3d.demo.sample import make_dataset
    from sam3d.train.join import TargetJoin
    from sam3d.train.store_checks import open_checked_store, verify_for_training

    with tempfile.TemporaryDirectory() as tmp:
        ds, episodes = make_dataset(Path(tmp) / "dataset", n_episodes=4, n_frames=40)
        write_sample_store(Path(tmp) / "store", Path(tmp) / "dataset", episodes, dim=1024)
        v = verify_for_training(Path(tmp) / "store", "full", progress=False)
        log(
            f"verify (full) of the store: {v.bytes_hashed / 1e6:.1f} MB in {v.seconds * 1e3:.0f} ms, "
            f"{v.gb_per_s:.2f} GB/s including the per-file parquet/header checks"
        )
        store = open_checked_store(Path(tmp) / "store")
        with_targets, without = TargetJoin(store), TargetJoin(None)
        rng = np.random.default_rng(0)
        decode, plain, joined = [], [], []
        for b in range(batches + 2):
            idx = rng.choice(len(ds), batch, replace=False)
            t = time.perf_counter()
            samples = [ds[int(i)] for i in idx]  # the same decoded samples feed both collates
            t_decode = time.perf_counter() - t
            t_plain = t_join = 0.0
            for _ in range(3):  # collation is about a millisecond: the mean of 3 each, interleaved
                t = time.perf_counter()
                without(samples)
                t_plain += (time.perf_counter() - t) / 3
                t = time.perf_counter()
                with_targets(samples)
                t_join += (time.perf_counter() - t) / 3
            if b >= 2:
                decode.append(t_decode)
                plain.append(t_plain)
                joined.append(t_join)
        d, p, j = (statistics.median(x) for x in (decode, plain, joined))
        mw, mo = d + j, d + p
        log(
            f"batch of {batch} (median of {batches}): decode {d * 1e3:.1f} ms, collate {p * 1e3:.2f} ms, "
            f"collate + join {j * 1e3:.2f} ms; the join {(j - p) / batch * 1e3:.3f} ms per sample "
            f"({int(store.lookup(idx)[0].sum()) / batch:.0f} object tokens x 1024 fp16 per sample)"
        )
        return mw / mo


def sha256_gb_per_s(megabytes: int) -> tuple[float, float]:
    """-> (wall, per CPU-second) GB/s of sha256 over one file warm in the page cache, with the helper
    verification uses. On a shared machine the CPU figure is the one that carries over."""
    from sam3d.schemas.fileio import sha256_file

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "blob"
        path.write_bytes(os.urandom(megabytes << 20))
        sha256_file(path)  # warm
        t, c = time.perf_counter(), time.process_time()
        sha256_file(path)
        gb = (megabytes << 20) / 1e9
        return gb / (time.perf_counter() - t), gb / (time.process_time() - c)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=8, help="timed steps of each policy, after warm-up")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps of each policy first")
    p.add_argument("--batch", type=int, default=2, help="samples per step")
    p.add_argument(
        "--mask-fraction", type=float, default=0.15, help="share of image tokens that are object tokens"
    )
    p.add_argument("--join-batches", type=int, default=12, help="timed batches of the cache join benchmark")
    p.add_argument("--hash-mb", type=int, default=256, help="size of the file sha256 is timed on (MB)")
    p.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (1: steadier on a shared CPU)"
    )
    args = p.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    ratio = align_step_ratio(args.steps, args.warmup, args.batch, args.mask_fraction)
    print(
        f"BENCH align_step_ratio={ratio:.3f} target=<=1.10 {'PASS' if ratio <= 1.10 else 'FAIL'}", flush=True
    )
    ratio = cache_join_ratio(args.join_batches, 8)
    print(
        f"BENCH cache_join_ratio={ratio:.3f} target=<=1.05 {'PASS' if ratio <= 1.05 else 'FAIL'}", flush=True
    )
    wall, cpu = sha256_gb_per_s(args.hash_mb)
    log(
        f"sha256 of a {args.hash_mb} MB file (page cache): {wall:.2f} GB/s wall, {cpu:.2f} GB/s per CPU-second"
    )


if __name__ == "__main__":
    main()
