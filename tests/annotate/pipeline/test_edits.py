"""The edits file (`annotate/review/edits.py`) and `sam3d review`'s server without a browser: the file's
form and its errors (each bad case exit 2 through `sam3d annotate --edits`, naming episode and key, the
store untouched), a concurrent save that never loses the other's edit, and the server's security (403
without the token, 404 for any path it does not serve, 400 for a malformed POST with the file unchanged)."""

from __future__ import annotations

import http.client
import json
import threading

import pytest
from pipeline_helpers import annotate, copy_store, store_files

from sam3d.annotate.review import edits as E

EXAMPLE = """version = 1
[episodes.1]
status = "rejected"
reason = "the grasp fails"
[episodes.0]
boundaries = [140]
target.1 = "the blue box"
"""


def test_the_issue_example_parses_and_round_trips():
    edits = E.parse(EXAMPLE, "x.toml")
    assert edits.rejected == [1]
    ep0 = edits.episodes[0]
    assert ep0.boundaries == (140,) and ep0.targets == {1: "the blue box"} and ep0.status is None
    again = E.parse(E.dumps(edits), "y.toml")
    assert again == edits
    assert list(edits.supervision()) == [0]  # a rejection changes no supervision


def test_a_concurrent_save_keeps_the_other_edit_and_a_stale_one_is_refused(tmp_path):
    path = tmp_path / "store.edits.toml"
    # Two pages read the (absent) file; each saves its own episode: both edits are kept.
    blank = E.EpisodeEdit().digest()
    E.save_episode(path, 0, E.EpisodeEdit(boundaries=(3,)), blank)
    E.save_episode(path, 1, E.EpisodeEdit(status="rejected", reason="fails"), blank)
    now, _ = E.load(path)
    assert now.episodes[0].boundaries == (3,) and now.rejected == [1]
    # A third save of episode 0 made from what it was before the first: refused, the file as it was.
    before = path.read_bytes()
    with pytest.raises(E.EditsConflict, match="episode 0"):
        E.save_episode(path, 0, E.EpisodeEdit(note="late"), blank)
    assert path.read_bytes() == before


EPISODE_DIRS = ("subtasks", "frames", "tokens", "annotate")  # an episode's store files and its record

# Each bad case of the issue's item 1, and what the error must name.
BAD = {
    "unknown episode": ("[episodes.7]\nstatus = 'accepted'\n", ["episode 7", "unknown episode"]),
    "boundary out of range": (
        "[episodes.2]\nboundaries = [8]\n",
        ["episode 2", "boundaries[0]", "out of range"],
    ),
    "boundaries out of order": (
        "[episodes.2]\nsubtasks = [{text='a', target='cube'}, {text='b', target='cube'}, {text='c', "
        "target='cube'}]\nboundaries = [5, 3]\n",
        ["episode 2", "boundaries[1]", "out of order"],
    ),
    "too many subtasks": (
        "[episodes.0]\nsubtasks = [" + ", ".join(["{text='a', target='cube'}"] * 9) + "]\n",
        ["episode 0", "subtasks", "too many"],
    ),
    "wrong number of boundaries": (
        "[episodes.0]\nboundaries = [3]\n",
        ["episode 0", "boundaries", "1 subtasks"],
    ),
    "target of a missing subtask": ("[episodes.0]\ntarget.3 = 'bowl'\n", ["episode 0", "target.3"]),
    "unknown key": ("[episodes.0]\nboundary = [3]\n", ["episode 0", "'boundary'", "unknown key"]),
    "rejection without a reason": ("[episodes.1]\nstatus = 'rejected'\n", ["episode 1", "reason"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_edits_file_exits_2_naming_episode_and_key_and_leaves_the_store(
    case, tmp_path, small_dataset, reference_store
):
    store = copy_store(reference_store, tmp_path / "store")
    before = store_files(store)
    text, names = BAD[case]
    path = tmp_path / "bad.edits.toml"
    path.write_text("version = 1\n" + text)
    code, output = annotate(str(small_dataset), "--out", str(store), "--preset", "tiny", "--edits", str(path))
    assert code == 2, output
    assert "Traceback" not in output
    for n in [str(path), *names]:
        assert n in " ".join(output.split()), f"{n!r} not in {output}"
    assert store_files(store) == before


# --- the server, over real HTTP on 127.0.0.1 -------------------------------------------------------------
@pytest.fixture(scope="module")
def served(tmp_path_factory, gt_store):
    from sam3d.annotate.review.server import Review, make_server

    edits = tmp_path_factory.mktemp("review") / "gt.edits.toml"
    edits.write_text("version = 1\n[episodes.0]\nnote = 'first look'\n")
    review = Review(gt_store, edits)
    server, url = make_server(review)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield review, server.server_address, url
    server.shutdown()
    server.server_close()


def _request(address, method: str, path: str, token: str | None = None, body: bytes | None = None):
    conn = http.client.HTTPConnection(*address, timeout=30)
    headers = {"X-Review-Token": token} if token else {}
    conn.request(method, path, body=body, headers=headers)
    r = conn.getresponse()
    return r.status, r.read()


def test_the_server_binds_loopback_and_prints_a_tokened_url(served):
    review, address, url = served
    assert address[0] == "127.0.0.1"
    assert url == f"http://127.0.0.1:{address[1]}/?token={review.token}" and len(review.token) >= 20


@pytest.mark.parametrize("path", ["/", "/api/episodes", "/api/episode/0", "/api/frame/0/0/0.png"])
def test_any_request_without_the_right_token_is_403(served, path):
    review, address, _ = served
    assert _request(address, "GET", path)[0] == 403
    assert _request(address, "GET", path, token="x" + review.token[1:])[0] == 403
    assert _request(address, "GET", path + ("&" if "?" in path else "?") + "token=nope")[0] == 403
    assert _request(address, "POST", "/api/episode/0", body=b"{}")[0] == 403


@pytest.mark.parametrize(
    "path",
    [
        "/../../etc/passwd",
        "/%2e%2e/%2e%2e/etc/passwd",
        "/api/frame/0/0/../../../../etc/passwd",
        "/manifest.json",
        "/journal.jsonl",
        "/api/episode/99",
        "/api/frame/0/5/0.png",
        "/api/frame/0/0/999.png",
    ],
)
def test_paths_it_does_not_serve_are_404(served, path):
    review, address, _ = served
    status, body = _request(address, "GET", path, token=review.token)
    assert status == 404, body
    assert b"root:" not in body


def test_the_page_and_the_api_answer_with_the_token(served):
    review, address, _ = served
    status, page = _request(address, "GET", "/?token=" + review.token)
    assert status == 200 and b"sam3d review" in page
    # Self-contained: no script, style or image fetched from elsewhere (there is no internet here).
    assert b"<script src" not in page and b"http://" not in page and b"https://" not in page
    status, body = _request(address, "GET", "/api/episodes", token=review.token)
    listing = json.loads(body)
    assert status == 200 and {r["episode"] for r in listing["episodes"]} == set(review.reader.done)
    status, png = _request(address, "GET", "/api/frame/1/1/2.png", token=review.token)
    assert status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "body, reason",
    [
        (b"not json", "not JSON"),
        (b'{"edit": {"boundary": [2]}}', "unknown key 'boundary'"),
        (b'{"edit": {"status": "maybe"}}', "status"),
        (b'{"edit": {"boundaries": [3, 2]}}', "out of order"),
        (b'{"edit": {"boundaries": [1000]}}', "out of range"),
        (b'{"edit": {"target": {"7": "cup"}}}', "target.7"),
        (b'{"edit": {}, "extra": 1}', "expected a JSON object"),
        (b"[]", "expected a JSON object"),
    ],
)
def test_a_malformed_post_is_400_with_the_reason_and_the_file_unchanged(served, body, reason):
    review, address, _ = served
    before = review.edits_path.read_bytes()
    status, answer = _request(address, "POST", "/api/episode/0", token=review.token, body=body)
    assert status == 400, answer
    assert reason in json.loads(answer)["error"]
    assert review.edits_path.read_bytes() == before


def test_a_post_saves_one_episode_and_a_stale_one_is_409(served):
    review, address, _ = served
    _, body = _request(address, "GET", "/api/episode/1", token=review.token)
    digest = json.loads(body)["digest"]
    edit = {"status": "rejected", "reason": "wrong object"}
    post = json.dumps({"expected": digest, "edit": edit}).encode()
    status, answer = _request(address, "POST", "/api/episode/1", token=review.token, body=post)
    assert status == 200, answer
    saved, _ = E.load(review.edits_path)
    assert saved.rejected == [1] and saved.episodes[0].note == "first look"  # the other entry kept
    assert "--edits" in json.loads(answer)["command"]
    before = review.edits_path.read_bytes()
    status, answer = _request(
        address, "POST", "/api/episode/1", token=review.token, body=post
    )  # stale digest
    assert status == 409 and review.edits_path.read_bytes() == before


def test_an_edited_episode_reuses_what_its_edit_left_and_equals_a_fresh_run(
    tmp_path, small_dataset, reference_store
):
    """Retargeting subtask 1 of episode 2 re-tracks that subtask only (subtask 0's grounding and the
    targets of rows whose masks did not change are kept), and the episode's files are byte-identical to
    a fresh run with the same edit and its own step cache."""
    import json

    store = copy_store(reference_store, tmp_path / "store")
    before = store_files(store)
    edits = tmp_path / "e.toml"
    edits.write_text('version = 1\n[episodes.2]\ntarget.1 = "yellow dish"\n')
    code, output = annotate(
        str(small_dataset), "--out", str(store), "--preset", "tiny", "--edits", str(edits)
    )
    assert code == 0, output
    assert (
        "1 episode(s) recomputed" in output and "target of subtask 1 'green block' -> 'yellow dish'" in output
    )
    ran = json.loads((store / "annotate_summary.json").read_text())["edits"]["ran"]["2"]
    after = store_files(store)
    changed = [k for k in after if after[k] != before.get(k) and k.split("/")[0] in EPISODE_DIRS]
    # Episode 2's files alone (its targets may come out the same: the tiny detector's masks need not move).
    assert "subtasks/chunk-000/episode_000002.json" in changed and all("episode_000002" in k for k in changed)
    fresh = tmp_path / "fresh"
    code, output = annotate(
        str(small_dataset),
        "--out",
        str(fresh),
        "--preset",
        "tiny",
        "--episodes",
        "2:3",
        "--edits",
        str(edits),
    )
    assert code == 0, output
    record = json.loads((fresh / "annotate/chunk-000/episode_000002.json").read_text())
    # The fresh run tracked both subtasks; the edited one re-tracked subtask 1 alone.
    assert ran["segmenter"] < record["calls"]["segmenter"]
    for kind in ("subtasks", "frames", "tokens"):
        rel = next(k for k in after if k.startswith(kind + "/") and "episode_000002" in k)
        assert (fresh / rel).read_bytes() == after[rel], rel


def test_the_cli_prints_the_url_and_warns_for_another_host(gt_store, tmp_path, monkeypatch):
    """`sam3d review`: the URL with its token on stdout; binding anything but 127.0.0.1 needs --host and
    is warned about. (The server is stopped at once, as by Ctrl-C.)"""
    from http.server import ThreadingHTTPServer

    from typer.testing import CliRunner

    from sam3d.cli import app

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ThreadingHTTPServer, "serve_forever", interrupted)
    edits = tmp_path / "e.toml"
    res = CliRunner().invoke(app, ["review", str(gt_store), "--edits", str(edits)])
    assert res.exit_code == 0, res.output
    assert "http://127.0.0.1:" in res.output and "?token=" in res.output and "reachable" not in res.output
    res = CliRunner().invoke(app, ["review", str(gt_store), "--edits", str(edits), "--host", "0.0.0.0"])
    assert res.exit_code == 0 and "--host 0.0.0.0" in res.output and "other machines" in res.output
    res = CliRunner().invoke(app, ["review", str(tmp_path / "none")])
    assert res.exit_code == 2 and "no manifest" in res.output
