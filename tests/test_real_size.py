"""Real-size pi0 through `sam3d export`, plain lerobot's `PI0Policy.from_pretrained` and `lerobot-eval`.

The slow test runs benchmarks/real_size.py's train, export, reload and eval parts (its BENCH lines must all
PASS): a real pi0 built and saved as a `sam3d train` checkpoint, exported, reloaded in a process that imports
no project module, `select_action` giving a 7-D action, then lerobot's own LIBERO eval on the export.

Why real size and not smaller: the smallest pi0 that lerobot 0.6.1's config can express has
`paligemma_variant = action_expert_variant = "gemma_300m"`, but lerobot hard-codes SigLIP's projection to
2048 while that Gemma is 1024 wide, so its prefix cannot be built (the fast test below pins this; when
lerobot fixes it, that test fails and the slow test should move to gemma_300m via `--paligemma`).

On this 2-core CPU the four parts took about 14 minutes (train 7, export 0.5, reload 3, eval 4) with a peak
RSS of 22.8 GiB (lerobot-eval building pi0 in fp32 and reading the export): the bf16 weights are computed in
fp32 here (`--compute`, the CPU has no bf16 arithmetic). Needs a machine with 24 GB.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _pi0(variant: str):
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0 import PI0Config, PI0Policy

    cfg = PI0Config(paligemma_variant=variant, action_expert_variant="gemma_300m", device="cpu")
    cfg.input_features = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 256, 256)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    cfg.device = "meta"  # after validation: shapes only, no memory
    with torch.device("meta"):
        return PI0Policy(cfg)


@pytest.mark.slow  # builds 2-3 B-parameter pi0s on the meta device: about 2 minutes on this CPU
@pytest.mark.parametrize(("variant", "runs"), [("gemma_300m", False), ("gemma_2b", True)])
def test_which_pi0_lerobot_can_run_a_prefix_for(variant, runs):
    import torch

    model = _pi0(variant).model
    images = [torch.zeros(1, 3, 224, 224, device="meta")]
    masks = [torch.ones(1, dtype=torch.bool, device="meta")]
    tokens = torch.zeros(1, 48, dtype=torch.long, device="meta")
    lang_mask = torch.ones(1, 48, dtype=torch.bool, device="meta")
    if runs:
        embs, *_ = model.embed_prefix(images, masks, tokens, lang_mask)
        assert tuple(embs.shape) == (1, 256 + 48, 2048)
    else:  # SigLIP's tokens come out 2048 wide, the gemma_300m language embeddings 1024
        with pytest.raises(RuntimeError, match="[Ss]izes of tensors must match"):
            model.embed_prefix(images, masks, tokens, lang_mask)


@pytest.mark.slow  # about 14 minutes and 23 GB of RAM on this CPU
def test_real_pi0_export_reloads_in_plain_lerobot_and_runs_lerobot_eval(tmp_path):
    env = os.environ | {"HF_HUB_OFFLINE": "1"}
    proc = subprocess.run(
        [
            sys.executable, str(ROOT / "benchmarks" / "real_size.py"), "--part", "train,export,reload,eval",
            "--work", str(tmp_path / "work"), "--eval-steps", "5", "--episodes", "1", "--frames", "4",
        ],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600,
    )  # fmt: skip
    lines = [line for line in proc.stdout.splitlines() if line.startswith("BENCH ")]
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    names = [re.match(r"BENCH real_size_(\w+)_ran=1 target=>=1 PASS", line) for line in lines]
    assert [m.group(1) for m in names if m] == ["train", "export", "reload", "eval"], lines
    reload = next(line for line in lines if "real_size_reload" in line)
    assert "7-D action" in reload and "none of the project's" in reload
    assert (tmp_path / "work" / "eval" / "eval_info.json").is_file()
