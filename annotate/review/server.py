"""`sam3d review STORE`: a local web page over a store and its edits file (the standard library's
`ThreadingHTTPServer`, one self-contained page, `page.html`).

Routes (every one needs the run's token, `?token=` or the `X-Review-Token` header, else 403):

    GET  /                                  the page
    GET  /api/episodes                      the episodes worst first (inspect's figures), each one's status
    GET  /api/episode/N                     its subtasks, timeline facts and edit (with the edit's digest)
    GET  /api/frame/N/CAMERA/FRAME.png      one camera-frame with mask, box and token grid drawn (inspect's)
    POST /api/episode/N                     {"expected": digest, "edit": {...}}: validated like the file

Anything else is 404: nothing is read from a path the request names, so nothing outside the store and the
edits file can be served. A POST that breaks the form is 400 with the reason and leaves the file as it was;
one whose episode another save changed meanwhile is 409.
"""

from __future__ import annotations

import hmac
import json
import re
import secrets
import threading
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from sam3d.annotate.review import edits as edits_io
from sam3d.annotate.review.apply import changed
from sam3d.annotate.review.command import annotate_command
from sam3d.errors import UserError

MAX_BODY = 1 << 20  # a POST is one episode's edit: a few KB
_FRAME = re.compile(r"/api/frame/(\d+)/(\d+)/(\d+)\.png")
_EPISODE = re.compile(r"/api/episode/(\d+)")


class ReviewError(UserError, ValueError):
    """The store cannot be reviewed (not a store, nothing finished)."""


@dataclass
class Review:
    """The state the page reads and writes: the store (read-only) and the edits file."""

    store: Path
    edits_path: Path
    token: str = field(default_factory=lambda: secrets.token_urlsafe(18))

    def __post_init__(self) -> None:
        from sam3d.annotate.report.stats import episode_stats
        from sam3d.schemas.store import StoreError, StoreReader

        try:
            self.reader = StoreReader(self.store)
        except (StoreError, ValueError) as e:
            raise ReviewError(str(e)) from None
        if not self.reader.done:
            raise ReviewError(f"{self.store}: no finished episode to review (run `sam3d annotate` first)")
        stats = [episode_stats(self.reader, e) for e in sorted(self.reader.done)]
        self.stats = {s.episode_index: s for s in sorted(stats, key=lambda s: (s.badness(), s.episode_index))}
        self.command = annotate_command(self.store, self.edits_path)
        self._frames: dict[tuple[int, int], list[np.ndarray]] = {}  # (episode, camera) -> decoded frames
        self._lock = threading.Lock()
        edits_io.read_current(self.edits_path)  # a malformed edits file is refused before serving

    # --- what the routes return -------------------------------------------------------------------
    def episodes(self) -> dict[str, Any]:
        current, etag = edits_io.read_current(self.edits_path)
        rows = []
        for e, s in self.stats.items():
            ed = current.episodes.get(e)
            rows.append(
                {
                    "episode": e,
                    "frames": s.frames,
                    "subtasks": len(s.subtasks),
                    "without_target": round(100 * s.without_target_fraction, 1),
                    "mean_mask_area": None
                    if not np.isfinite(s.mean_mask_area)
                    else round(100 * s.mean_mask_area, 2),
                    "status": (ed.status if ed is not None else None) or "",
                    "edited": ed is not None and ed.supervision is not None,
                }
            )
        return {"store": str(self.store), "edits": str(self.edits_path), "etag": etag, "episodes": rows}

    def episode(self, e: int) -> dict[str, Any]:
        s = self.stats[e]
        current, _ = edits_io.read_current(self.edits_path)
        ed = current.episodes.get(e, edits_io.EpisodeEdit())
        return {
            "episode": e,
            "frames": s.frames,
            "cameras": list(self.reader.cameras),
            "subtasks": [
                {k: x[k] for k in ("text", "target", "destination", "start_frame", "end_frame")}
                for x in s.subtasks
            ],
            "no_target_frames": s.no_target_frames,
            "assignment": s.assignment,
            "edit": ed.to_table(),
            "digest": ed.digest(),
        }

    def frame_png(self, e: int, camera: int, frame: int) -> bytes | None:
        import io

        from PIL import Image

        from sam3d.annotate.report.draw import PALETTE, draw_frame

        s = self.stats[e]
        if not (0 <= camera < len(self.reader.cameras) and 0 <= frame < s.frames):
            return None
        rgb = self._decoded(e, camera)[frame]
        row = self.reader.rows(e).slice(frame * len(self.reader.cameras) + camera, 1).to_pylist()[0]
        k = row["subtask_index"]
        label = f"[{k}] {s.subtasks[k]['text']}  -> target: {s.subtasks[k]['target']}"
        img = draw_frame(rgb, row, label, PALETTE[k % len(PALETTE)], self.reader.manifest.student_grid, 256)
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        return buf.getvalue()

    def _decoded(self, e: int, camera: int) -> list[np.ndarray]:
        from sam3d.annotate.ingest.lerobot import LeRobotSource
        from sam3d.annotate.report.draw import dataset_root

        with self._lock:  # one decode per (episode, camera); the last few kept for scrubbing
            key = (e, camera)
            if key not in self._frames:
                src = LeRobotSource(dataset_root(self.store, self.reader.manifest), episodes=[e])
                ep = next(iter(src.episodes()))
                self._frames[key] = list(ep.frames(self.reader.cameras[camera]))
                while len(self._frames) > 8:
                    self._frames.pop(next(iter(self._frames)))
            return self._frames[key]

    def save(self, e: int, body: Any) -> dict[str, Any]:
        """Validate a POSTed edit like the file's (`edits.parse_episode`, `edits.check_episodes`) and save
        it (`edits.save_episode`); -> the file's etag, the entry's digest and what `--edits` will redo."""
        if not isinstance(body, dict) or set(body) - {"expected", "edit"} or "edit" not in body:
            raise edits_io.EditsError(f"episode {e}: expected a JSON object {{expected, edit}}")
        edit = edits_io.parse_episode(body["edit"], f"episode {e}")
        s = self.stats[e]
        edits_io.check_episodes(
            edits_io.Edits({e: edit}), {e: s.frames}, {e: len(s.subtasks)}, str(self.edits_path)
        )
        expected = body.get("expected")
        etag = edits_io.save_episode(
            self.edits_path, e, edit, expected if isinstance(expected, str) else None
        )
        return {"etag": etag, "digest": edit.digest(), **self.pending()}

    def pending(self) -> dict[str, Any]:
        """The command that applies the edits file, and how many episodes and frames it recomputes."""
        from sam3d.schemas.store import read_manifest

        current, _ = edits_io.read_current(self.edits_path)
        applied = read_manifest(self.store).edits  # read again: an `--edits` run may have applied it since
        redo = [e for e in changed(current, applied) if e in self.stats]
        return {
            "command": self.command,
            "recompute_episodes": redo,
            "recompute_frames": sum(self.stats[e].frames for e in redo),
            "rejected": current.rejected,
        }


def _handler(review: Review) -> type[BaseHTTPRequestHandler]:
    page = files("sam3d.annotate.review").joinpath("page.html").read_bytes()

    class Handler(BaseHTTPRequestHandler):
        server_version = "sam3d-review"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
            pass  # requests are not the user's output

        def _authorised(self, query: dict[str, list[str]]) -> bool:
            given = self.headers.get("X-Review-Token") or (query.get("token") or [""])[0]
            return hmac.compare_digest(given.encode(), review.token.encode())

        def _send(self, status: int, body: bytes, kind: str = "application/json") -> None:
            self.send_response(status)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, status: int, obj: Any) -> None:
            self._send(status, (json.dumps(obj) + "\n").encode())

        def _route(self) -> tuple[str, dict] | None:
            url = urlsplit(self.path)
            query = parse_qs(url.query)
            if not self._authorised(query):
                self._json(
                    HTTPStatus.FORBIDDEN, {"error": "a valid token is needed (the URL sam3d review printed)"}
                )
                return None
            return url.path, query

        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            routed = self._route()
            if routed is None:
                return
            path, _ = routed
            if path == "/":
                return self._send(HTTPStatus.OK, page, "text/html; charset=utf-8")
            if path == "/api/episodes":
                return self._json(HTTPStatus.OK, review.episodes() | review.pending())
            if (m := _EPISODE.fullmatch(path)) and int(m.group(1)) in review.stats:
                return self._json(HTTPStatus.OK, review.episode(int(m.group(1))))
            if (m := _FRAME.fullmatch(path)) and int(m.group(1)) in review.stats:
                png = review.frame_png(*map(int, m.groups()))
                if png is not None:
                    return self._send(HTTPStatus.OK, png, "image/png")
            self._json(HTTPStatus.NOT_FOUND, {"error": f"not found: {path}"})

        def do_POST(self) -> None:  # noqa: N802
            routed = self._route()
            if routed is None:
                return
            path, _ = routed
            m = _EPISODE.fullmatch(path)
            if m is None or int(m.group(1)) not in review.stats:
                return self._json(HTTPStatus.NOT_FOUND, {"error": f"not found: {path}"})
            length = int(self.headers.get("Content-Length") or 0)
            if not 0 < length <= MAX_BODY:
                return self._json(
                    HTTPStatus.BAD_REQUEST, {"error": f"a body of 1..{MAX_BODY} bytes is needed"}
                )
            try:
                body = json.loads(self.rfile.read(length))
            except ValueError as e:
                return self._json(HTTPStatus.BAD_REQUEST, {"error": f"not JSON: {e}"})
            try:
                return self._json(HTTPStatus.OK, review.save(int(m.group(1)), body))
            except edits_io.EditsConflict as e:
                return self._json(HTTPStatus.CONFLICT, {"error": str(e)})
            except edits_io.EditsError as e:
                return self._json(HTTPStatus.BAD_REQUEST, {"error": str(e)})

    return Handler


def make_server(review: Review, host: str = "127.0.0.1", port: int = 0) -> tuple[ThreadingHTTPServer, str]:
    """The server (not started: `serve_forever`) and the URL to open, with the token."""
    server = ThreadingHTTPServer((host, port), _handler(review))
    server.daemon_threads = True
    shown = host if host not in ("0.0.0.0", "::") else "127.0.0.1"
    return server, f"http://{shown}:{server.server_address[1]}/?token={review.token}"
