"""`make demo`: the whole path on the bundled synthetic sample, with tiny models, on a CPU in minutes.

1. write the sample dataset (LeRobot v3, by lerobot's own writer: `sam3d.demo.sample`) into the demo folder,
2. `sam3d annotate` it with `--preset tiny` (resumable: rerunning the demo reuses the finished store),
3. `sam3d inspect` it (PNG frames, MP4s, report.html),
4. `sam3d train --cache STORE --out RUN --preset tiny --steps N` (stage two, a separate command: annotate
   never imports train),
and print where everything is. Each stage is run as the `sam3d` command a user would type.

The tiny models have random weights: their boxes and masks land anywhere. The demo shows the plumbing
(and what `inspect` draws); real checkpoints (`--preset default`) give real masks.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

from sam3d import console


def _sam3d(*args: str) -> None:
    """Run one stage as the `sam3d` command a user would type; it logs its libraries' output in its own
    output folder. A failed stage stops the demo with the stage's exit code."""
    cmd = [sys.executable, "-m", "sam3d.cli", *args, *(["--quiet"] if console.is_quiet() else [])]
    console.say(f"\n$ sam3d {' '.join(shlex.quote(a) for a in args)}")
    code = subprocess.run(cmd).returncode
    if code:
        console.error(f"`sam3d {args[0]}` failed (exit {code}); its output is above")
        raise SystemExit(code)


def _has_command(name: str) -> bool:
    from sam3d.cli import COMMANDS

    return name in COMMANDS


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="demo folder (created)")
    p.add_argument("--episodes", type=int, default=4, help="sample episodes to make")
    p.add_argument("--frames", type=int, default=24, help="frames per sample episode")
    p.add_argument("--steps", type=int, default=4, help="training steps")
    p.add_argument("--quiet", action="store_true", help=console.QUIET_HELP)
    args = p.parse_args(argv)
    console.set_quiet(args.quiet)
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    dataset, store, run, models = out / "sample_dataset", out / "store", out / "train_run", out / "models"
    log = out / "demo.log"
    if not (dataset / "meta" / "info.json").is_file():
        from sam3d.demo.sample import make_dataset

        console.say(
            f"writing the sample dataset ({args.episodes} episodes x {args.frames} frames, 2 cameras) to {dataset}"
        )
        shutil.rmtree(dataset, ignore_errors=True)
        # lerobot's writer: the AV1 encoder's banner, the mp4 muxer and datasets' bars go to demo.log.
        with console.library_log(log):
            make_dataset(dataset, n_episodes=args.episodes, n_frames=args.frames)
    _sam3d("annotate", str(dataset), "--out", str(store), "--preset", "tiny", "--models-dir", str(models))
    _sam3d("inspect", str(store), "--out", str(out / "inspect"))
    trained = False
    if _has_command("train"):
        shutil.rmtree(run, ignore_errors=True)  # the demo's own run folder: a fresh short run each time
        _sam3d(
            "train", "--cache", str(store), "--out", str(run), "--preset", "tiny", "--steps", str(args.steps)
        )
        trained = True
    else:
        console.say("\n(`sam3d train` is not available in this checkout: skipping stage two)")
    lines = [
        f"\ndemo finished in {time.perf_counter() - t0:.0f} s. Outputs:",
        f"  sample dataset (LeRobot v3)   {dataset}",
        f"  feature store                 {store}   (summary: {store / 'annotate_summary.json'})",
        f"  inspection report             {out / 'inspect' / 'report.html'}   (PNG frames, MP4 per camera)",
    ]
    if trained:
        lines.append(f"  training run                  {run}   (metrics.jsonl, loss_curve.png, checkpoints/)")
    lines += [
        f"  library output (logs)         {log}, {store / 'annotate' / 'annotate.log'}, "
        f"{out / 'inspect' / 'inspect.log'}" + (f", {run / 'train.log'}" if trained else ""),
        "  note: --preset tiny models have random weights, so their masks land anywhere; the report shows "
        "what the real models' supervision would look like laid out.",
    ]
    console.result("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
