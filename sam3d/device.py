"""The device rule, one place for every stage: `auto` is the CUDA GPU when torch sees one, else the CPU;
`auto` dtype is bfloat16 on a GPU and float32 on the CPU. A device asked for and not present is an error,
never a silent fallback to the CPU."""

from __future__ import annotations

from sam3d.errors import UserError


class DeviceError(UserError, ValueError):
    """A device or dtype that cannot be had here (the message says which and why)."""


def resolve_device(device: str | None = "auto") -> str:
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError(f"device {device!r} asked for, but torch sees no CUDA GPU")
    return str(device)


def resolve_dtype(dtype: str | None, device: str):
    """'auto' -> bfloat16 on a GPU, float32 on CPU; else 'float32' | 'bfloat16' | 'float16' (or fp32/bf16/fp16)."""
    import torch

    if dtype in (None, "auto"):
        return torch.bfloat16 if device.startswith("cuda") else torch.float32
    table = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
    aliases = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}
    name = aliases.get(str(dtype), str(dtype))
    if name not in table:
        raise DeviceError(f"dtype {dtype!r}: expected one of auto, {', '.join(table)} (or bf16, fp32, fp16)")
    return table[name]
