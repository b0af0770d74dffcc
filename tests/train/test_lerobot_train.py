"""`sam3d train --print-lerobot-command` round trip: the printed command, run through lerobot's own training
entry point (`lerobot.scripts.lerobot_train:main`, the `lerobot-train` console script), trains the alignment
loss on the tiny store; the same command without `--policy.align_store` refuses to train the action loss
alone. One subprocess runs both (the imports are most of its time)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import json, sys
from lerobot.scripts.lerobot_train import main
with_store, without, result = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3]
out = {}
sys.argv = with_store
main()
sys.argv = without
try:
    main()
    out["without"] = None
except Exception as e:
    out["without"] = [type(e).__name__, str(e)]
json.dump(out, open(result, "w"))
"""


def test_printed_lerobot_command_trains_the_alignment_through_lerobots_entry_point(sample_store, tmp_path):
    from sam3d.cli import app

    out = tmp_path / "lerobot_run"
    env = {"SAM3D_CACHE": str(tmp_path / "cache")}
    res = CliRunner().invoke(
        app,
        ["train", "--cache", str(sample_store), "--out", str(out), "--steps", "2", "--batch-size", "2"]
        + ["--print-lerobot-command"],
        env=env,
    )
    assert res.exit_code == 0, res.output
    assert not out.exists()  # printed, not trained
    line = next(x for x in res.stdout.splitlines() if x.startswith("lerobot-train "))
    args = shlex.split(line)
    assert f"--policy.align_store={sample_store.resolve()}" in args
    assert "--policy.type=pi0_align" in args and "--policy.tiny.width=64" in args
    assert "--steps=2" in args and "--batch_size=2" in args

    without = [a for a in args if not a.startswith("--policy.align_store=")]
    without = [
        a if not a.startswith("--output_dir=") else f"--output_dir={tmp_path / 'bare'}" for a in without
    ]
    result = tmp_path / "result.json"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(args), json.dumps(without), str(result)],
        cwd=ROOT,
        env=os.environ | env | {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"},
        capture_output=True,
        text=True,
        timeout=900,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-3000:]
    # lerobot's own logger prints the policy's loss dict each step: the alignment loss was computed.
    align = [float(v) for v in re.findall(r"step:\d+ .*align_loss:([0-9.]+)", log)]
    assert len(align) == 2 and max(align) > 0, log[-3000:]
    ckpt = out / "checkpoints" / "000002" / "pretrained_model"
    assert json.loads((ckpt / "config.json").read_text())["align_store"] == str(sample_store.resolve())
    steps = json.loads((ckpt / "policy_preprocessor.json").read_text())["steps"]
    assert steps[0]["class"].endswith("AlignTargetJoinStep")

    name, message = json.loads(result.read_text())["without"]
    assert name == "UnjoinedBatchError" and "--policy.align_store=DIR" in message

    # `sam3d export` of a lerobot-train checkpoint drops the join: plain lerobot loads it without sam3d.
    from sam3d.train.export import ExportConfig
    from sam3d.train.export import run as export

    exported = export(ExportConfig(checkpoint=str(out / "checkpoints" / "000002"), out=str(tmp_path / "x")))
    steps = json.loads((exported / "policy_preprocessor.json").read_text())["steps"]
    assert not any("AlignTargetJoinStep" in s.get("class", "") for s in steps)
