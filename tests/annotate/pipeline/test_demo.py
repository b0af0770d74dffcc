"""`make demo` end to end: sample -> annotate -> inspect -> train (about a minute; default tier, since the
demo is the first command a newcomer runs), and what it prints: our lines only, never the libraries'."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

# A line of our progress output (`description: k/total unit, elapsed Xs`) or of tqdm's (`k/total [00:00`).
PROGRESS = re.compile(r"\d+(/\d+)? \w+, elapsed \d|\d+(/\d+)?\s*\[\d\d:\d\d|\w+ \[\d\d:\d\d")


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
    printed = res.stdout + res.stderr
    # The libraries' output (the AV1 encoder's banner, the mp4 muxer, model-shard and Map bars) is not
    # on the terminal...
    for noise in ("Svt[", "[mp4 @", "Writing model shards", "Map:", "/s]", "Traceback"):
        assert noise not in printed, f"{noise!r} printed:\n{printed}"
    assert "\r" not in printed  # no bar redrawn in place (a pipe gets plain lines)
    for line in printed.splitlines():
        assert len(PROGRESS.findall(line)) <= 1, f"two messages on one line: {line!r}"
    assert res.stderr == "", res.stderr
    # ... but in the log of the command that made it (redirected, not lost).
    assert "Svt[" in (out / "demo.log").read_text()
    # The demo ends by saying where everything is.
    tail = res.stdout.rstrip().splitlines()[-8:]
    assert any(line.startswith("demo finished in ") for line in tail)
    assert any(str(out / "inspect" / "report.html") in line for line in tail)
    assert any("library output" in line and str(out / "demo.log") in line for line in tail)
    summary = json.loads((out / "store" / "annotate_summary.json").read_text())
    assert summary["verify"] == 0 and summary["episodes"] == 2
    assert (out / "inspect" / "report.html").is_file()
    assert list((out / "inspect").glob("episode_*/frame_*.png"))
    assert (out / "train_run").is_dir()
