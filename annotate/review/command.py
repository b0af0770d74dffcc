"""The `sam3d annotate ... --edits FILE` command line that applies an edits file to a store: the store's
own run (its `annotate_summary.json` config), with the options that differ from their defaults."""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path

# Fields that are not options of that command line (or are set here).
_SKIP = {"dataset", "out", "edits", "overwrite", "dry_run", "progress", "shard", "extra", "gpu"}


def annotate_command(store: Path, edits: Path) -> str:
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.summary import SUMMARY

    try:
        config = json.loads((store / SUMMARY).read_text())["config"]
    except (OSError, ValueError, KeyError):
        config = {}
    args = ["sam3d", "annotate", str(config.get("dataset", "DATASET")), "--out", str(store)]
    defaults = {f.name: f.default for f in dataclasses.fields(AnnotateConfig)}
    defaults["episodes"] = "0:"
    for name, value in config.items():
        if name in _SKIP or name not in defaults or value == _plain(defaults[name]):
            continue
        flag = "--" + name.replace("_", "-")
        if name == "step_cache" and Path(value) == store / "step_cache":
            continue
        if isinstance(value, bool):
            args.append(flag if value else f"--no-{name.replace('_', '-')}")
        elif name == "cameras":
            args += [a for cam in value for a in ("--camera", cam)]
        elif value is not None:
            args += [flag, str(value)]
    args += ["--edits", str(edits)]
    return shlex.join(args)


def _plain(v):
    return str(v) if isinstance(v, Path) else v
