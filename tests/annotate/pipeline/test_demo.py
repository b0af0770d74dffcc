"""`make demo` end to end: sample -> annotate -> inspect -> train (about a minute; default tier, since the
demo is the first command a newcomer runs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def test_demo_runs_and_says_where_the_outputs_are(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "sam3d.demo",
            "--out",
            str(out),
            "--episodes",
            "2",
            "--frames",
            "6",
            "--steps",
            "2",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=1200,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    for line in ("feature store", "inspection report", "training run"):
        assert line in res.stdout
    summary = json.loads((out / "store" / "annotate_summary.json").read_text())
    assert summary["verify"] == 0 and summary["episodes"] == 2
    assert (out / "inspect" / "report.html").is_file()
    assert list((out / "inspect").glob("episode_*/frame_*.png"))
    assert (out / "train_run").is_dir()
