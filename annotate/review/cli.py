"""`sam3d review STORE [--edits FILE]` (Typer shell only: builds the `Review` and serves it)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from sam3d import console
from sam3d.shell import user_errors

app = typer.Typer(add_completion=False)
LOOPBACK = "127.0.0.1"


def default_edits(store: Path) -> Path:
    """The edits file beside the store (outside it): `STORE.edits.toml`."""
    return store.resolve().parent / f"{store.resolve().name}.edits.toml"


@app.command("review")
def review_cmd(
    store: Annotated[Path, typer.Argument(help="The feature store folder written by `sam3d annotate`.")],
    edits: Annotated[
        Path | None,
        typer.Option(help="The edits file to read and write (default: STORE.edits.toml beside the store)."),
    ] = None,
    host: Annotated[
        str,
        typer.Option(
            help="Address to bind. Anything but 127.0.0.1 exposes the page to the network (warned)."
        ),
    ] = LOOPBACK,
    port: Annotated[int, typer.Option(help="Port to listen on (default: a free one).")] = 0,
) -> None:
    """Review a store's supervision in a browser: the episodes worst first, timelines with draggable subtask
    boundaries, frames with their masks and token grids, editable targets, accept / reject. Saving writes
    the edits file; the page shows the `sam3d annotate --edits` command that applies it."""
    from sam3d.annotate.review.server import Review, make_server

    with user_errors():
        review = Review(store, (edits or default_edits(store)).resolve())
        if host != LOOPBACK:
            console.warn(f"--host {host}: the review page is reachable from other machines (token only)")
        try:
            server, url = make_server(review, host, port)
        except OSError as e:
            from sam3d.errors import UserError

            raise UserError(f"--host {host} --port {port}: cannot listen ({e})") from None
    console.say(f"edits file: {review.edits_path}")
    console.result(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        console.say("stopped")
    finally:
        server.server_close()
