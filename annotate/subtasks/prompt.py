"""The decomposition prompt, shipped as package data (`prompts/<name>.txt`) with a version.

A prompt file has a `=== system ===` and a `=== user ===` section; the user section holds the literal
`{instruction}` slot (substituted by string replacement, so JSON braces in the prompt need no escaping).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from importlib import resources

DEFAULT_PROMPT = "decompose-v1"
_SYSTEM, _USER = "=== system ===", "=== user ==="


@dataclass(frozen=True)
class Prompt:
    name: str  # e.g. "decompose-v1": the version is part of the name, bumped when the text changes
    system: str
    user_template: str

    @property
    def version(self) -> str:
        """Name plus a hash of the text, so an edited prompt never reuses cached answers of the old one."""
        digest = hashlib.sha256(f"{self.system}\0{self.user_template}".encode()).hexdigest()[:8]
        return f"{self.name}+{digest}"

    def messages(self, instruction: str) -> list[dict[str, str]]:
        """Chat messages (OpenAI format) asking for the decomposition of `instruction`."""
        return [
            {"role": "system", "content": self.system},
            {"role": "user", "content": self.user_template.replace("{instruction}", instruction.strip())},
        ]


def load_prompt(name: str = DEFAULT_PROMPT) -> Prompt:
    """Load a packaged prompt by name (`annotate/subtasks/prompts/<name>.txt`)."""
    files = resources.files("sam3d.annotate.subtasks") / "prompts"
    path = files / f"{name}.txt"
    if not path.is_file():
        known = sorted(p.name.removesuffix(".txt") for p in files.iterdir() if p.name.endswith(".txt"))
        raise ValueError(f"unknown prompt {name!r}; packaged prompts: {known}")
    text = path.read_text(encoding="utf-8")
    if _SYSTEM not in text or _USER not in text or text.index(_SYSTEM) > text.index(_USER):
        raise ValueError(f"prompt {name!r} needs a '{_SYSTEM}' section followed by a '{_USER}' section")
    system, user = text.split(_USER, 1)
    system = system.split(_SYSTEM, 1)[1].strip()
    user = user.strip()
    if "{instruction}" not in user:
        raise ValueError(f"prompt {name!r}: the user section has no {{instruction}} slot")
    return Prompt(name=name, system=system, user_template=user)
