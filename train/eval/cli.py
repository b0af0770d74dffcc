"""`sam3d eval libero|calvin` and `sam3d probe`. Imports stay light here; the work happens in `run` functions.

Exit codes: 0 done; 2 bad input (checkpoint, store, option values; the message names what); 4 the simulator
the command needs is not installed (the message says how to install it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sam3d import console
from sam3d.shell import Device, config_from, fail, user_errors
from sam3d.train.eval.calvin import CalvinEvalConfig
from sam3d.train.eval.libero import FULL_TRIALS, LiberoEvalConfig
from sam3d.train.eval.libero_env import SUITES

eval_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Evaluate a trained policy in simulation (LIBERO, CALVIN) under the paper's protocols.",
)


@eval_app.callback()
def _eval_group() -> None:
    """Evaluate a trained policy in simulation (LIBERO, CALVIN) under the paper's protocols."""


SUITE_CHOICES = [*SUITES, "all"]
# Bad input of a simulation run: a checkpoint or dataset that is not there or does not load.
BAD_INPUT = (ValueError, FileNotFoundError)
Label = Annotated[str, typer.Option(help="Row label for this policy in table.md.")]


def _int_list(text: str | None, what: str) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise fail(f"{what} must be a comma-separated list of integers, got {text!r}") from None


@eval_app.command("libero")
def libero_cmd(
    policy: Path = typer.Option(
        ...,
        "--policy",
        help="Policy checkpoint folder (`sam3d train`/`sam3d export` output, "
        "or any lerobot pi0 checkpoint with its processors).",
    ),
    suite: str = typer.Option(
        "all", "--suite", help="LIBERO suite: spatial, object, goal, 10 (LIBERO-Long) or all."
    ),
    trials: int = typer.Option(
        FULL_TRIALS,
        "--trials",
        min=1,
        max=FULL_TRIALS,
        help="Trials per task (trial i starts from fixed initial state i); 50 is the protocol.",
    ),
    out: Path = typer.Option(
        Path("eval_libero"),
        "--out",
        help="Output folder: results.json, table.md, episodes.jsonl (resumable), videos/.",
    ),
    tasks: str | None = typer.Option(
        None, "--tasks", help="Only these task ids of each suite, e.g. 0,1 (a quick run; not the protocol)."
    ),
    max_steps: int | None = typer.Option(
        None,
        "--max-steps",
        min=1,
        help="Cap on policy steps per episode (a quick run; default openpi's 220/280/300/520).",
    ),
    videos: int = typer.Option(
        LiberoEvalConfig.videos,
        "--videos",
        min=0,
        help="Rollout videos per suite (first trial of the first N tasks).",
    ),
    workers: int = typer.Option(
        LiberoEvalConfig.workers,
        "--workers",
        min=1,
        help="Simulator processes, each with its own env (about 3.5 GB each); the policy is batched over "
        "them. The results are those of --workers 1.",
    ),
    device: Device = LiberoEvalConfig.device,
    label: Label = LiberoEvalConfig.label,
) -> None:
    """Roll out a policy in LIBERO under openpi's protocol.

    50 fixed initial states x 10 tasks per suite, replan every 5 steps, 10 wait steps, 224 px input. Writes
    per-task success (results.json), the paper's Table 1 with our row beside it (table.md) and a few videos.
    """
    options = dict(locals())  # every parameter, named as the config field it sets
    from sam3d.train.eval import libero_env as le

    if suite not in SUITE_CHOICES:
        raise fail(f"--suite {suite!r}: choose one of {', '.join(SUITE_CHOICES)}")
    suites = tuple(le.SUITES.values()) if suite == "all" else (le.SUITES[suite],)
    # The simulator's, robosuite's and lerobot's output goes to OUT/eval.log.
    with user_errors(*BAD_INPUT), console.library_log(out / "eval.log"):
        le.prepare_libero()
        from sam3d.train.eval.libero import run

        cfg = config_from(
            LiberoEvalConfig, options, ignore=("suite",), suites=suites, tasks=_int_list(tasks, "--tasks")
        )
        results = run(cfg)
    rates = {k: f"{100 * v['success_rate']:.1f}%" for k, v in results["suites"].items()}
    console.result(
        f"success {rates}; wrote {out / 'results.json'} and {out / 'table.md'} (library output eval.log)"
    )


@eval_app.command("calvin")
def calvin_cmd(
    policy: Path = typer.Option(
        ..., "--policy", help="Policy checkpoint folder trained on CALVIN ABC (lerobot format)."
    ),
    dataset: Path | None = typer.Option(
        None,
        "--dataset",
        help="A CALVIN dataset folder (e.g. task_ABC_D) whose validation/.hydra/merged_config.yaml makes the "
        "env; default: env D from calvin_env's own configs (the same env, no dataset needed).",
    ),
    out: Path = typer.Option(
        Path("eval_calvin"), "--out", help="Output folder: results.json, table.md, chains.jsonl (resumable)."
    ),
    chains: int = typer.Option(
        CalvinEvalConfig.chains,
        "--chains",
        min=1,
        max=CalvinEvalConfig.chains,
        help="Evaluation chains (the official 1000; the first 500 are the paper's comparison).",
    ),
    ep_len: int = typer.Option(
        CalvinEvalConfig.ep_len, "--ep-len", min=1, help="Env steps allowed per subtask (the protocol's 360)."
    ),
    replan: int = typer.Option(
        CalvinEvalConfig.replan, "--replan", min=1, help="Actions executed from each predicted chunk."
    ),
    workers: int = typer.Option(
        CalvinEvalConfig.workers,
        "--workers",
        min=1,
        help="Simulator processes, each with its own env D; the policy is batched over them. The per-chain "
        "results are those of --workers 1.",
    ),
    device: Device = CalvinEvalConfig.device,
    label: Label = CalvinEvalConfig.label,
) -> None:
    """CALVIN ABC->D in CALVIN's simulator under the official protocol (make install-calvin).

    The chains of get_sequences(1000) in order, 5 language subtasks each, in env D; 360 steps per subtask, a
    chain stopping at its first failure, CALVIN's task oracle judging; success at 1..5 and average length,
    over the first 500 chains and all. Writes results.json, table.md and chains.jsonl (resumable).
    """
    options = dict(locals())  # every parameter, named as the config field it sets
    from sam3d.train.eval import calvin

    with user_errors(*BAD_INPUT), console.library_log(out / "eval.log"):
        calvin.require_calvin()
        results = calvin.run(config_from(CalvinEvalConfig, options))
    console.result(
        f"average length {results['first_500']['average_length']:.2f} (first 500), "
        f"{results['all']['average_length']:.2f} (all {results['all']['chains']}); wrote {out / 'table.md'} "
        "(library output eval.log)"
    )


from sam3d.train.eval.annotate_cli import CONTEXT as _ANNOTATE_CONTEXT  # noqa: E402
from sam3d.train.eval.annotate_cli import annotate_cmd  # noqa: E402

eval_app.command("annotate", context_settings=_ANNOTATE_CONTEXT)(annotate_cmd)


probe_app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Frozen-representation probe: how recoverable the 3-D targets are from layer-m features.",
)


@probe_app.command()
def probe_cmd(
    policy: list[str] = typer.Option(
        ...,
        "--policy",
        help="Checkpoint folder, optionally NAME=PATH; repeat to compare "
        "(e.g. --policy baseline=runs/pi0 --policy aligned=runs/ours).",
    ),
    cache: Path = typer.Option(
        ...,
        "--cache",
        help="Feature store (`sam3d annotate` output) with the targets; its "
        "manifest names the LeRobot dataset the frames come from.",
    ),
    out: Path = typer.Option(
        Path("probe_out"), "--out", help="Output folder: probe.json, probe.md, probe.png."
    ),
    dataset: Path | None = typer.Option(
        None, "--dataset", help="LeRobot dataset root, if not where the store's manifest says."
    ),
    layer: int | None = typer.Option(
        None,
        "--layer",
        min=1,
        help="Gemma layer m (1-based) whose image tokens are "
        "probed; default the aligned policy's align_layer.",
    ),
    holdout: float = typer.Option(
        0.25,
        "--holdout",
        min=0.0,
        max=0.9,
        help="Fraction of episodes held out (at least one); the probe loss is reported on them.",
    ),
    steps: int = typer.Option(400, "--steps", min=1, help="Probe optimiser steps."),
    hidden: int = typer.Option(1024, "--hidden", min=1, help="Hidden width of the 2-layer probe MLP."),
    max_frames: int = typer.Option(
        2000, "--max-frames", min=1, help="Frames sampled per split for features (memory)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the split, sampling and probe initialisation."),
    feature_norm: str = typer.Option(
        "none",
        "--feature-norm",
        help="Feature normalisation before the probe: none, "
        "token (parameter-free LayerNorm per token) or channel (train-split z-score).",
    ),
    device: Device = "auto",  # ProbeConfig.device (train/probe.py imports torch)
) -> None:
    """Probe how recoverable the cached 3-D targets are from a frozen policy's layer-m image tokens.

    The whole VLA is frozen; only a 2-layer MLP is trained, with the alignment's masked normalised MSE, and
    its loss is reported on held-out episodes. Several --policy give a comparison table and plot.
    """
    options = dict(locals())  # every parameter, named as the config field it sets
    from sam3d.train import probe

    named = []
    for i, item in enumerate(policy):
        name, sep, path = item.partition("=")
        named.append((name, Path(path)) if sep else (Path(item).name or f"policy{i}", Path(item)))
    if len({n for n, _ in named}) != len(named):
        raise fail(f"policy names must differ: {[n for n, _ in named]} (use NAME=PATH)")
    cfg = config_from(probe.ProbeConfig, options, ignore=("policy",), policies=tuple(named))
    with user_errors(*BAD_INPUT, KeyError), console.library_log(out / "probe.log"):
        results = probe.run(cfg)
    lines = [
        f"{r['name']}: held-out probe loss {r['heldout_loss']:.4f} (train {r['train_loss']:.4f})"
        for r in results["policies"]
    ]
    console.result(
        "\n".join([*lines, f"wrote {out / 'probe.md'}, {out / 'probe.png'} (library output probe.log)"])
    )
