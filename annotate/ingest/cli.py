"""`sam3d ingest inspect` and `sam3d ingest convert` (Typer shell only: each builds a frozen config and
calls a pure function; heavy imports happen inside the commands)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from sam3d import console
from sam3d.annotate.ingest.convert import ConvertConfig
from sam3d.schemas.fileio import atomic_write
from sam3d.shell import command_from, user_errors

ingest_app = typer.Typer(
    help="Read LeRobot v3, ROS 1 / ROS 2 bags, MCAP and CALVIN; convert bags and MCAP into LeRobot v3.",
    no_args_is_help=True,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


@dataclass(frozen=True)
class InspectConfig:
    file: Path
    mapping_out: Path | None = None
    overwrite: bool = False
    json: bool = False
    camera_keys: tuple[str, ...] | None = None  # a LeRobot dataset's feature choice, overridden
    state_key: str | None = None
    action_key: str | None = None


@ingest_app.command("inspect")
def inspect_cmd(
    file: Annotated[
        Path,
        typer.Argument(
            help="A .bag, .db3 or .mcap file, a ROS 2 bag folder, a folder of bags, a LeRobot dataset folder "
            "or a CALVIN split folder."
        ),
    ],
    mapping_out: Annotated[
        Path | None,
        typer.Option(
            help="Write the proposed mapping (TOML) here, to edit and pass to `convert --mapping`. Without it "
            "the proposal is printed."
        ),
    ] = InspectConfig.mapping_out,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing --mapping-out file.")
    ] = InspectConfig.overwrite,
    json: Annotated[
        bool,
        typer.Option(
            "--json",
            help="Print the report as JSON (topics, notes, the proposed mapping's text) for scripts.",
        ),
    ] = InspectConfig.json,
    camera_keys: Annotated[
        list[str] | None,
        typer.Option(
            "--camera-keys",
            help="A LeRobot dataset: the camera features to use (repeatable or comma-separated; default: "
            "every video/image feature).",
        ),
    ] = None,
    state_key: Annotated[
        str | None, typer.Option(help="A LeRobot dataset: the state feature (default: found by what it is).")
    ] = InspectConfig.state_key,
    action_key: Annotated[
        str | None, typer.Option(help="A LeRobot dataset: the action feature (default: found by what it is).")
    ] = InspectConfig.action_key,
) -> None:
    """List topics, types, counts, rates and the time span (one line per topic), and propose a mapping.
    For a LeRobot dataset: its cameras, state and action (what was chosen and why), present and absent
    episodes."""
    cams = tuple(k.strip() for c in camera_keys or () for k in c.split(",") if k.strip()) or None
    with user_errors():
        run_inspect(InspectConfig(file, mapping_out, overwrite, json, cams, state_key, action_key))


def run_inspect(config: InspectConfig) -> None:
    """The report (a table that is never wrapped, or JSON) is the result; library output is discarded
    (there is no output folder to log it in); with --json off a terminal there are no progress lines."""
    with console.library_log(None):
        _run_inspect(config)


def _run_inspect(config: InspectConfig) -> None:
    import json

    from sam3d.annotate.ingest import detect_format
    from sam3d.annotate.ingest.base import IngestError

    kind = detect_format(config.file)
    if kind != "ros":
        summary = _inspect_dataset(
            config.file,
            camera_keys=config.camera_keys,
            state_key=config.state_key,
            action_key=config.action_key,
        )
        if config.mapping_out:
            raise IngestError("a LeRobot or CALVIN input needs no mapping; nothing written", file=config.file)
        console.result(json.dumps(summary, indent=1) if config.json else _dataset_line(summary))
        return
    from sam3d.annotate.ingest.inspect import inspect_path, report_json, table_lines

    reading = (
        contextlib.nullcontext(console.Bar("reading", None, "messages"))
        if config.json and not console.is_terminal()
        else console.progress("reading", unit="messages", transient=True)
    )
    with reading as bar:
        report = inspect_path(config.file, progress=bar.advance)
    out = Path(config.mapping_out) if config.mapping_out else None
    if out is not None:
        if report.proposal is None:
            raise IngestError("no camera topic to propose a mapping from; nothing written", file=config.file)
        if out.exists() and not config.overwrite:
            raise IngestError("mapping file exists (pass --overwrite to replace it)", file=out)
    if config.json:
        console.result(json.dumps(report_json(report), indent=1))
    else:
        lines = [f"{config.file}  ({report.duration_s:.2f} s, {report.message_count} messages)", ""]
        lines += table_lines(report)
        lines += [f"note: {note}" for note in report.notes]
        if report.proposal is None:
            lines.append("no camera topic found: no mapping proposed")
        elif out is None:
            lines += ["", "proposed mapping (write it with --mapping-out M.toml):"]
        if report.proposal is not None and out is None:
            lines.append(report.mapping_text().rstrip("\n"))
        console.result("\n".join(lines))
    if out is not None:
        atomic_write(out, report.mapping_text())
        console.warn(  # on stderr: stdout holds the report alone (JSON with --json)
            f"wrote the proposed mapping to {out}: check it, then `sam3d ingest convert {config.file} "
            f"--mapping {out} --out DIR`"
        )


def _inspect_dataset(path: Path, **keys) -> dict:
    from sam3d.annotate.ingest import open_source

    src = open_source(path, **keys)
    n = frames = 0
    last = None
    present = []
    for ep in src.episodes():
        n += 1
        frames += ep.length
        present.append(ep.episode_index)
        last = ep
    summary = {"path": str(path), "kind": type(src).__name__, "episodes": n, "frames": frames}
    if last is not None:
        summary |= {
            "fps": last.fps,
            "cameras": list(last.camera_keys),
            "state_dim": int(last.state.shape[1]),
            "action_dim": int(last.action.shape[1]),
        }
    choice = getattr(src, "choice", None)
    if choice is not None:  # a LeRobot dataset: what was chosen and why, what is present and absent
        summary |= {
            "features": choice.to_dict(),
            "present_episodes": present,
            "absent_episodes": {str(e): why for e, why in sorted(src.absent.items())},
        }
    return summary


def _dataset_line(s: dict) -> str:
    if not s["episodes"]:
        return f"{s['path']}: no episodes"
    head = (
        f"{s['path']}: {s['kind']}, {s['episodes']} episodes, {s['frames']} frames at {s['fps']:g} fps, cameras "
        f"{', '.join(s['cameras'])}, state {s['state_dim']}, action {s['action_dim']}; "
        "read directly, no mapping needed"
    )
    if "features" not in s:
        return head
    from sam3d.annotate.ingest.lerobot_local import short_list

    f, why = s["features"], s["features"]["why"]

    def reason(role: str, option: str) -> str:
        return why[role] if why[role].startswith("--") else f"{why[role]}; override with {option}"

    lines = [
        head,
        f"  cameras: {', '.join(f['cameras'])} ({reason('cameras', '--camera-keys')})",
        f"  state:   {f['state']} [{s['state_dim']}] ({reason('state', '--state-key')})",
        f"  action:  {f['action']} [{s['action_dim']}] ({reason('action', '--action-key')})",
        f"  episodes present: {short_list(s['present_episodes'], 20)}",
    ]
    absent = s["absent_episodes"]
    if absent:
        first = next(iter(absent))
        lines.append(
            f"  episodes absent (files missing): {short_list([int(e) for e in absent], 20)}; e.g. episode "
            f"{first}: {absent[first]}"
        )
    return "\n".join(lines)


# Every option of `sam3d ingest convert`, in --help order; type and default are ConvertConfig's.
CONVERT_OPTIONS = {
    "src": typer.Argument(
        help="Input: bag / MCAP file, ROS 2 bag folder, folder of bags, LeRobot dataset folder or hub repo id, "
        "or CALVIN split folder."
    ),
    "mapping": typer.Option(
        "--mapping",
        "-m",
        help="Mapping TOML (needed for bags and MCAP; write one with `sam3d ingest inspect`).",
    ),
    "out": typer.Option(
        "--out", "-o", help="Output folder for the LeRobot v3 dataset (must not exist unless --overwrite)."
    ),
    "skip_bad_episodes": typer.Option(
        "--skip-bad-episodes",
        help="Leave out bad episodes, recording each with its reason in meta/sam3d_ingest.json, instead of "
        "failing.",
    ),
    "overwrite": typer.Option(
        "--overwrite", help="Replace an existing --out folder (only once the new dataset is complete)."
    ),
    "repo_id": "Repo id stored in the dataset (default local/<out name>).",
    "vcodec": "Video codec for lerobot's encoder: h264, hevc, libsvtav1, libaom-av1.",
    "pix_fmt": "Pixel format; yuv444p keeps colour edges sharp, yuv420p is lerobot's default.",
    "crf": "Quality (lower is better and larger).",
    "video_backend": "Decoder for LeRobot inputs: pyav or torchcodec (needs system FFmpeg).",
    "max_episodes": "Stop after this many episodes.",
}


@ingest_app.command("convert")
@command_from(ConvertConfig, CONVERT_OPTIONS, types={"crf": int, "pix_fmt": str})
def convert_cmd(**options) -> None:
    """Write SRC as a LeRobot v3 dataset with lerobot's own writer (videos encoded, stats computed)."""
    with user_errors():
        run_convert(ConvertConfig(**options))


def run_convert(config: ConvertConfig) -> None:
    """Convert with one progress line (frames, the episode being written); the encoders' and lerobot's
    output goes to OUT/convert.log."""
    from sam3d.annotate.ingest.convert import run
    from sam3d.annotate.ingest.lerobot_v21 import convert_v21, is_v2, summary_line

    if is_v2(config.src):  # a LeRobot v2.x folder: lerobot's converter, on the episodes present
        console.say(f"converting the LeRobot v2.1 dataset {config.src} to v3.0 with lerobot's converter")
        with console.library_log(Path(config.out) / "convert.log"):
            report = convert_v21(Path(config.src), Path(config.out), config.overwrite)
        console.result(
            summary_line(report, Path(config.out)) + f"; library output in {Path(config.out) / 'convert.log'}"
        )
        return
    with (
        console.library_log(Path(config.out) / "convert.log"),
        console.progress("converting", unit="frames") as bar,
    ):
        state = {"n": 0}

        def on_episode(ep) -> None:
            state["n"] += 1
            bar.update(status=f"episode {state['n']}")

        report = run(config, on_frame=bar.advance, on_episode=on_episode)
    dropped = sum(int(e.get("dropped_ticks", 0)) for e in report.episodes)
    absent = [s["episode_index"] for s in report.skipped if "absent from the local copy" in s["reason"]]
    for s in report.skipped:
        if s["episode_index"] not in absent:
            console.warn(f"skipped episode {s['episode_index']}: {s['reason']}")
    if absent:  # a partial local copy: one note, the reasons in the report
        from sam3d.annotate.ingest.lerobot_local import short_list

        console.warn(
            f"{len(absent)} episode(s) absent from the local copy (files missing), not converted: "
            f"{short_list(absent)}; each with its file in {Path(config.out) / 'meta' / 'sam3d_ingest.json'}"
        )
    console.result(
        f"wrote {len(report.episodes)} episodes, {report.frames} frames to {report.out} "
        f"({report.fps_throughput:.1f} frames/s)"
        + (
            f"; {dropped} clock ticks dropped by sync (per episode in meta/sam3d_ingest.json)"
            if dropped
            else ""
        )
        + f"; library output in {Path(config.out) / 'convert.log'}"
    )
