"""Training metrics: one JSON line per logged step (`metrics.jsonl`), TensorBoard scalars (`tb/`), and the
loss-curve PNG drawn from the JSONL at the end. Only the main process writes."""

from __future__ import annotations

import json
import math
from pathlib import Path

METRICS = "metrics.jsonl"
TENSORBOARD = "tb"
LOSS_CURVE = "loss_curve.png"


class Metrics:
    def __init__(self, run: Path, start_step: int, enabled: bool = True):
        self.path, self.enabled = run / METRICS, enabled
        self._tb = None
        if not enabled:
            return
        # A resumed run continues the log: drop lines past the checkpoint (a run killed after it logged
        # further steps would otherwise leave them twice).
        if self.path.exists():
            kept = [
                line for line in self.path.read_text().splitlines() if json.loads(line)["step"] <= start_step
            ]
            self.path.write_text("".join(line + "\n" for line in kept))
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(str(run / TENSORBOARD), purge_step=start_step + 1)
        self._file = open(self.path, "a")  # noqa: SIM115 (open for the whole run, closed in close())

    def log(self, step: int, values: dict[str, float]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps({"step": step, **values}) + "\n")
        self._file.flush()
        for k, v in values.items():
            self._tb.add_scalar(f"train/{k}", v, step)

    def close(self) -> None:
        if self.enabled:
            self._file.close()
            self._tb.close()


def read_metrics(run: Path) -> list[dict]:
    path = run / METRICS
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def plot_loss_curve(run: Path) -> Path:
    """`loss_curve.png`: flow and alignment loss against step, from `metrics.jsonl`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(run)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, key, title in (
        (axes[0], "flow_loss", "action (flow matching)"),
        (axes[1], "align_loss", "alignment"),
    ):
        pts = [(r["step"], r[key]) for r in rows if key in r and math.isfinite(r[key])]
        if pts:
            ax.plot(*zip(*pts, strict=True), lw=1)
        ax.set_title(f"{title} loss")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = run / LOSS_CURVE
    tmp = out.with_name("loss_curve.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(out)
    return out
