"""`sam3d export`: a `pi0_align` checkpoint -> a plain lerobot `pi0` checkpoint (the projector dropped).

The output loads with `PI0Policy.from_pretrained(DIR)` and runs on RGB + language (+ state) alone, like any
pi0: `config.json` (type `pi0`, the same pi0 fields), `model.safetensors` (every pi0 weight, nothing else),
the pre/post-processors (normalisation statistics, tokenizer step) and, for a tiny pi0, `tiny_pi0.json` with
the sizes lerobot's config cannot express (load it with `load_plain_pi0`, or inside `sam3d.train.tiny.tiny_pi0`).
Before anything is renamed into place the weights are checked, key by key and shape by shape, against a
`PI0Policy` built from the exported config on the meta device (no memory, any size).
"""

from __future__ import annotations

import json
import shutil
from contextlib import nullcontext
from dataclasses import dataclass, fields
from pathlib import Path

from sam3d.errors import UserError
from sam3d.schemas.fileio import replace_dir
from sam3d.train import checkpoint as ckpt_io
from sam3d.train.tiny import TINY_SIDECAR, tiny_pi0, tiny_spec_of

PREPROCESSOR = "policy_preprocessor.json"
TOKENIZER_DIR = "tokenizer"


class ExportError(UserError, ValueError):
    """The input is not a pi0_align checkpoint, or the output folder is taken."""


@dataclass(frozen=True)
class ExportConfig:
    checkpoint: str
    out: str
    ema: bool | None = None  # None: the EMA weights when the run kept them, else the raw weights
    overwrite: bool = False


def resolve_checkpoint(path: Path) -> tuple[Path, Path | None]:
    """A run folder, a checkpoint folder or its `pretrained_model` -> (pretrained_model, checkpoint or None)."""
    path = Path(path)
    candidates = [path / ckpt_io.CHECKPOINTS / ckpt_io.LAST, path, path / ckpt_io.PRETRAINED]
    for c in candidates:
        pre = c / ckpt_io.PRETRAINED if (c / ckpt_io.PRETRAINED).is_dir() else c
        if (pre / "config.json").is_file() and (pre / "model.safetensors").is_file():
            pre = pre.resolve()
            return pre, pre.parent if (pre.parent / ckpt_io.STATE).is_dir() else None
    raise ExportError(
        f"{path}: no pi0_align checkpoint here (a run folder, RUN/checkpoints/<step> or its "
        "pretrained_model/ holding config.json and model.safetensors)"
    )


def run(cfg: ExportConfig) -> Path:
    """Write the plain pi0 checkpoint of `cfg.checkpoint` to `cfg.out`; returns `cfg.out`."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.pi0 import PI0Config
    from safetensors.torch import load_file, save_file

    from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
    from sam3d.train.policy.modeling_pi0_align import PROJECTOR_PREFIX

    pretrained, checkpoint = resolve_checkpoint(Path(cfg.checkpoint))
    out = Path(cfg.out)
    if out.exists() and any(out.iterdir()) and not cfg.overwrite:
        raise ExportError(f"{out} exists and is not empty; pass --overwrite to replace it")
    align_cfg = PreTrainedConfig.from_pretrained(pretrained)
    if not isinstance(align_cfg, PI0AlignConfig):
        raise ExportError(
            f"{pretrained}: a '{align_cfg.type}' checkpoint; export reads pi0_align checkpoints"
        )

    state = load_file(str(pretrained / "model.safetensors"))
    ema = ckpt_io.load_ema(checkpoint) if checkpoint is not None else None
    if cfg.ema and ema is None:
        raise ExportError(f"{pretrained}: --ema asked, but the run kept no EMA weights")
    if ema is not None and cfg.ema is not False:
        state.update({k: v.to(state[k].dtype) for k, v in ema.items()})
    state = {k: v for k, v in state.items() if not k.startswith(PROJECTOR_PREFIX)}

    plain = PI0Config(**{f.name: getattr(align_cfg, f.name) for f in fields(PI0Config) if f.init})
    check_against_pi0(plain, state, align_cfg.tiny)

    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    plain._save_pretrained(tmp)
    save_file(state, str(tmp / "model.safetensors"), metadata={"format": "pt"})
    for f in pretrained.iterdir():  # the processors: their JSON and their state (normalisation statistics)
        if f.name.startswith("policy_") and f.suffix in (".json", ".safetensors"):
            shutil.copy2(f, tmp / f.name)
    _drop_align_join(tmp / PREPROCESSOR)
    tok = Path(align_cfg.tokenizer_name)
    if tok.is_dir():  # a local tokenizer travels with the checkpoint
        shutil.copytree(tok, tmp / TOKENIZER_DIR)
        _point_tokenizer_at(tmp / PREPROCESSOR, out.resolve() / TOKENIZER_DIR)
    if align_cfg.tiny is not None:
        (tmp / TINY_SIDECAR).write_text(align_cfg.tiny.to_json())
    provenance = {
        "source": str(pretrained),
        "ema": ema is not None and cfg.ema is not False,
        "dropped": "align_projector.*",
        "tensors": len(state),
    }
    ckpt_io.write_json(tmp / "sam3d_export.json", provenance)
    replace_dir(tmp, out)
    return out


def check_against_pi0(config, state: dict, tiny) -> None:
    """`state` must hold exactly the parameters of a `PI0Policy(config)`, shape for shape."""
    import copy

    import torch
    from lerobot.policies.pi0 import PI0Policy

    meta_cfg = copy.deepcopy(config)
    meta_cfg.device = "meta"  # after validation: lerobot's device check knows no 'meta'
    with torch.device("meta"), tiny_pi0(tiny) if tiny is not None else nullcontext():
        expected = {k: tuple(v.shape) for k, v in PI0Policy(meta_cfg).state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if got != expected:
        missing = sorted(set(expected) - set(got))
        extra = sorted(set(got) - set(expected))
        shapes = sorted(k for k in set(got) & set(expected) if got[k] != expected[k])
        raise ExportError(
            f"exported weights do not match pi0: missing {missing[:3]}, unexpected {extra[:3]}, "
            f"shape mismatches {shapes[:3]}"
        )


def _drop_align_join(preprocessor_json: Path) -> None:
    """A lerobot-train run's preprocessor starts with the target join (`--policy.align_store`): training
    only, and a class plain lerobot does not have, so the plain checkpoint goes without it."""
    if not preprocessor_json.is_file():
        return
    spec = json.loads(preprocessor_json.read_text())
    steps = [s for s in spec["steps"] if not s.get("class", "").endswith(".AlignTargetJoinStep")]
    if len(steps) != len(spec["steps"]):
        preprocessor_json.write_text(json.dumps(spec | {"steps": steps}, indent=2) + "\n")


def _point_tokenizer_at(preprocessor_json: Path, tokenizer_dir: Path) -> None:
    spec = json.loads(preprocessor_json.read_text())
    for step in spec.get("steps", []):
        if step.get("registry_name") == "tokenizer_processor":
            step.setdefault("config", {})["tokenizer_name"] = str(tokenizer_dir)
    preprocessor_json.write_text(json.dumps(spec, indent=2) + "\n")


def load_plain_pi0(path: str | Path):
    """A plain `PI0Policy` from an exported checkpoint, tiny or real-size, with every weight checked."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.pi0 import PI0Policy

    from sam3d.train.policy.modeling_pi0_align import load_weights

    path = Path(path)
    config = PreTrainedConfig.from_pretrained(path)
    spec = tiny_spec_of(path)
    with tiny_pi0(spec) if spec is not None else nullcontext():
        policy = PI0Policy(config)
    load_weights(policy, path)
    return policy.eval()
