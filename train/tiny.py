"""A tiny pi0: lerobot's real `PI0Policy` classes built with small widths, for tests, the demo and benchmarks.

lerobot 0.6.1 hard-codes pi0's sizes (Gemma-2B + Gemma-300M via `get_gemma_config`, SigLIP So400m and a
257152-token vocabulary inside `PaliGemmaWithExpertModel.__init__`). `tiny_pi0(spec)` swaps the three
module-level names that constructor looks up (`get_gemma_config` and the two HF model classes) for the
duration of a `with` block, so the model is built at `spec`'s sizes; everything after construction
(forward, sampling, save/load) is lerobot's unchanged code. The patch is needed only while a policy is
being *constructed*: `PI0AlignPolicy` does it itself when its config carries a `tiny` spec, and an exported
plain-pi0 checkpoint carries `tiny_pi0.json` beside its `config.json` (see `load_plain_pi0`).

Constraints kept from lerobot: 8 attention heads (the joint attention reshapes to `8 * head_dim`), the same
head_dim in both towers, SigLIP's patch size 14.

    from sam3d.train.tiny import TinyPi0Spec, tiny_pi0, make_tiny_tokenizer
    with tiny_pi0(TinyPi0Spec()):
        policy = PI0Policy(config)            # a 0.65 M-parameter pi0 (2 cameras)
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

TINY_SIDECAR = "tiny_pi0.json"
# The joint attention in lerobot's `compute_layer_complete` reshapes to 1 * 8 * head_dim.
_NUM_HEADS = 8
_PATCH = 14


@dataclass(frozen=True)
class TinyPi0Spec:
    """Sizes of a tiny pi0. Defaults keep pi0's proportions where cheap (MLP 8x width in the VLM, 4x in the
    expert, expert half as wide, attention width = VLM width) at 1/32 of the width and 2/9 of the depth."""

    width: int = 64  # Gemma (VLM) hidden size; real pi0: 2048
    depth: int = 4  # Gemma layers (both towers); real: 18
    mlp_dim: int = 512  # real: 16384 (8x)
    expert_width: int = 32  # action expert hidden size; real: 1024
    expert_mlp_dim: int = 128  # real: 4096 (4x)
    vision_width: int = 32  # SigLIP hidden size; real: 1152
    vision_depth: int = 2  # real: 27
    vision_mlp_dim: int = 128  # real: 4304
    vision_heads: int = 4  # real: 16
    vocab_size: int = 512  # real: 257152; the tiny tokenizer must fit in it

    def __post_init__(self):
        if self.width % _NUM_HEADS:
            raise ValueError(f"tiny pi0 width {self.width} must be a multiple of {_NUM_HEADS} (8 heads)")
        if self.vision_width % self.vision_heads:
            raise ValueError(
                f"vision width {self.vision_width} must be a multiple of its {self.vision_heads} heads"
            )
        if self.depth < 1 or self.vision_depth < 1:
            raise ValueError("a tiny pi0 needs at least one layer in each tower")

    @property
    def head_dim(self) -> int:
        return self.width // _NUM_HEADS

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def from_json(cls, text: str) -> TinyPi0Spec:
        return cls(**json.loads(text))


# Realistic proportions for timing (benchmarks/train_step.py): every width at 1/8 of pi0's, a third of the
# depth, the same token counts. Linear layers dominate attention here as in the real model.
BENCH_SPEC = TinyPi0Spec(
    width=256,
    depth=6,
    mlp_dim=2048,
    expert_width=128,
    expert_mlp_dim=512,
    vision_width=144,
    vision_depth=9,
    vision_mlp_dim=538,
    vision_heads=16,
)

# Re-entrant: PI0AlignPolicy patches itself, and a caller may already be inside `tiny_pi0` (same spec).
_patch_lock = threading.RLock()
_active: list[TinyPi0Spec] = []


@contextmanager
def tiny_pi0(spec: TinyPi0Spec) -> Iterator[None]:
    """Within the block, lerobot's pi0 constructors build a model at `spec`'s sizes. Nesting is allowed with
    the same spec (the inner block changes nothing) and refused with another."""
    from lerobot.policies.pi0 import modeling_pi0 as m

    # variant -> (width, mlp_dim): the VLM backbone and the action expert share depth, heads and head_dim
    widths = {"gemma_2b": (spec.width, spec.mlp_dim), "gemma_300m": (spec.expert_width, spec.expert_mlp_dim)}

    def gemma_config(variant: str):
        if variant not in widths:
            raise ValueError(f"Unknown variant: {variant}")
        width, mlp_dim = widths[variant]
        return m.GemmaConfig(
            width=width,
            depth=spec.depth,
            mlp_dim=mlp_dim,
            num_heads=_NUM_HEADS,
            num_kv_heads=1,
            head_dim=spec.head_dim,
        )

    with _patch_lock:
        if _active:
            if _active[-1] != spec:
                raise ValueError(f"tiny_pi0({spec}) inside tiny_pi0({_active[-1]}): one size at a time")
            yield
            return
        saved = m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM
        vlm_cls, expert_cls = saved[1], saved[2]

        def vlm(config):
            vc = config.vision_config
            vc.hidden_size, vc.num_hidden_layers = spec.vision_width, spec.vision_depth
            vc.intermediate_size, vc.num_attention_heads = spec.vision_mlp_dim, spec.vision_heads
            # lerobot hard-codes the SigLIP projection to 2048; it must equal the text width.
            vc.projection_dim = config.text_config.hidden_size
            config.text_config.vocab_size = spec.vocab_size
            config.image_token_index = spec.vocab_size - 1
            return vlm_cls(config=config)

        def expert(config):
            config.vocab_size = spec.vocab_size
            return expert_cls(config=config)

        m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = (
            gemma_config,
            vlm,
            expert,
        )
        _active.append(spec)
        try:
            yield
        finally:
            _active.pop()
            m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = saved


# A small fixed word list so the tiny tokenizer covers typical manipulation instructions even for tasks it
# was not built from; words outside it map to [UNK].
_BASE_TEXT = """
a an the and then on in into onto of to from at by with near next left right top bottom front back middle
center side inside outside up down open close pick place put move push pull turn lift stack grasp grab drop
slide rotate set take it them this that red blue green yellow white black orange purple pink brown gray grey
cube block bowl plate mug cup box bottle can drawer door cabinet shelf table stove basket tray object objects
gripper robot arm first second both all
"""
_BASE_WORDS = tuple(_BASE_TEXT.split())
SPECIAL_TOKENS = ("[PAD]", "[UNK]", "[BOS]", "[EOS]")


def make_tiny_tokenizer(texts: Iterable[str] = (), vocab_size: int = 512):
    """A word-level `PreTrainedTokenizerFast` (lower-cased, punctuation split off) over a base word list plus
    the words of `texts`; ids stay below `vocab_size` (the tiny pi0's embedding table). Stands in for the
    gated PaliGemma tokenizer offline; save it with `save_pretrained(dir)` and load it by path."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    words: dict[str, int] = {t: i for i, t in enumerate(SPECIAL_TOKENS)}
    probe = pre_tokenizers.Whitespace()
    for w in list(_BASE_WORDS) + [t for text in texts for t, _ in probe.pre_tokenize_str(text.lower())]:
        words.setdefault(w, len(words))
    # The last id is the image token of the tiny vocabulary (see tiny_pi0).
    if len(words) > vocab_size - 1:
        raise ValueError(
            f"tiny tokenizer needs {len(words)} ids but the tiny pi0 vocabulary has {vocab_size - 1}"
        )
    tok = Tokenizer(models.WordLevel(vocab=words, unk_token="[UNK]"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]", bos_token="[BOS]", eos_token="[EOS]"
    )


def tiny_spec_of(checkpoint_dir: str | Path) -> TinyPi0Spec | None:
    """The tiny spec recorded beside a plain-pi0 checkpoint (`tiny_pi0.json`), or None for a real-size one."""
    path = Path(checkpoint_dir) / TINY_SIDECAR
    return TinyPi0Spec.from_json(path.read_text()) if path.is_file() else None
