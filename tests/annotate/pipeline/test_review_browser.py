"""`sam3d review` as a person uses it, in a real browser (headless Chromium driven by selenium through
Debian's chromium-driver; `.ci/run` installs both): reject an episode with the keyboard, edit a target and
drag a boundary with the mouse, save; the edits file holds exactly that; `sam3d annotate --edits` with
the command the page shows recomputes the edited episode alone (the others' files byte-identical),
verify gives 0, and one training step leaves the rejected episode out of train_config.json. The page's
screenshots stay under the test's tmp dir (docs/images/review.png is one of them)."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import threading

import pytest
from pipeline_helpers import annotate, copy_store, store_files, verify_code

from sam3d.annotate.review import edits as E

webdriver = pytest.importorskip(
    "selenium.webdriver", reason="selenium is not installed (pip install selenium)"
)


def _chromium() -> tuple[str, str]:
    browser = next((p for n in ("chromium", "chromium-browser") if (p := shutil.which(n))), None)
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        pytest.skip("no Chromium here: `apt-get install chromium chromium-driver` (what .ci/run does)")
    return browser, driver


@pytest.fixture
def review_server(tmp_path, reference_store):
    """`sam3d review` on a copy of the reference store, as a subprocess; -> (store, edits, URL)."""
    store = copy_store(reference_store, tmp_path / "store")
    edits = tmp_path / "store.edits.toml"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sam3d.cli", "review", str(store), "--edits", str(edits)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=os.environ | {"PYTHONUNBUFFERED": "1"},
    )
    url: list[str] = []
    seen: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            seen.append(line)
            if line.startswith("http://127.0.0.1:") and "?token=" in line:
                url.append(line.strip())
                ready.set()
        ready.set()

    ready = threading.Event()
    threading.Thread(target=read, daemon=True).start()
    try:
        assert ready.wait(120) and url, "".join(seen)
        yield store, edits, url[0]
    finally:
        proc.terminate()
        proc.wait(30)


@pytest.mark.timeout(600)
def test_review_in_a_browser_then_annotate_verify_and_train(review_server, tmp_path, small_dataset):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as EC
    from selenium.webdriver.support.ui import WebDriverWait

    store, edits_path, url = review_server
    browser, driver_path = _chromium()
    before = store_files(store)
    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1000"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=webdriver.ChromeService(executable_path=driver_path), options=opts)
    shots = tmp_path / "screenshots"
    shots.mkdir()
    try:
        wait = WebDriverWait(driver, 60)
        driver.get(url)
        wait.until(EC.presence_of_element_located((By.CSS_SELECTOR, "tr.ep.current")))

        def open_episode(e: int) -> None:
            driver.find_element(By.CSS_SELECTOR, f'tr.ep[data-episode="{e}"]').click()
            wait.until(EC.text_to_be_present_in_element((By.ID, "title"), f"Episode {e}:"))

        def saved(e: int) -> None:
            wait.until(EC.text_to_be_present_in_element((By.ID, "message"), f"saved episode {e}"))

        # Keyboard: j moves to the next episode of the list, r rejects the one shown.
        first = driver.find_element(By.CSS_SELECTOR, "tr.ep.current").get_attribute("data-episode")
        order = [r.get_attribute("data-episode") for r in driver.find_elements(By.CSS_SELECTOR, "tr.ep")]
        driver.find_element(By.TAG_NAME, "body").send_keys("j")
        nxt = order[order.index(first) + 1]
        wait.until(EC.text_to_be_present_in_element((By.ID, "title"), f"Episode {nxt}:"))
        open_episode(1)
        driver.find_element(By.TAG_NAME, "body").send_keys("r")
        saved(1)
        wait.until(
            EC.text_to_be_present_in_element((By.CSS_SELECTOR, 'tr.ep[data-episode="1"] .status'), "rejected")
        )
        driver.save_screenshot(str(shots / "1-rejected.png"))

        # Episode 2 (two subtasks): drag its boundary one frame later, retarget subtask 1, save.
        open_episode(2)
        spans = lambda: [td.text for td in driver.find_elements(By.CSS_SELECTOR, "#subtasks td.span")]  # noqa: E731
        start = int(spans()[1].split("-")[0])
        timeline = driver.find_element(By.CSS_SELECTOR, ".timeline")
        frames = int(driver.find_element(By.ID, "scrub").get_attribute("max")) + 1
        handle = driver.find_element(By.CSS_SELECTOR, '.handle[data-boundary="0"]')
        step = timeline.size["width"] / frames
        ActionChains(driver).click_and_hold(handle).move_by_offset(int(step * 1.1), 0).release().perform()
        wait.until(lambda d: spans()[1].startswith(f"{start + 1}-"))
        target = driver.find_element(By.CSS_SELECTOR, 'input.target[data-subtask="1"]')
        target.clear()
        target.send_keys("yellow dish")
        driver.find_element(By.ID, "save").click()
        saved(2)
        wait.until(EC.text_to_be_present_in_element((By.ID, "pending"), "recomputes 1 episode(s)"))
        # Scrub to the moved boundary: the frame images follow the slider.
        driver.find_element(By.ID, "scrub").click()
        wait.until(
            lambda d: all(
                img.get_attribute("naturalWidth") not in (None, "0")
                for img in d.find_elements(By.CSS_SELECTOR, "img.frame")
            )
        )
        driver.save_screenshot(str(shots / "2-edited.png"))
        command = driver.find_element(By.ID, "command").text
        pending = driver.find_element(By.ID, "pending").text
    finally:
        driver.quit()

    # The edits file holds what was done, in the documented form; nothing in the store changed.
    edits, _ = E.load(edits_path)
    assert edits.rejected == [1] and edits.episodes[1].reason
    assert edits.episodes[2].boundaries == (start + 1,)
    assert edits.episodes[2].targets == {1: "yellow dish"} and edits.episodes[2].subtasks is None
    assert set(edits.episodes) == {1, 2}
    assert store_files(store) == before
    assert "episodes 2" in pending and f"--edits {edits_path}" in command

    # The command the page shows, run: only episode 2 is recomputed.
    args = shlex.split(command)
    assert args[:3] == ["sam3d", "annotate", str(small_dataset)]
    code, output = annotate(*args[2:])
    assert code == 0, output
    assert "edits " in output and "1 episode(s) recomputed" in output and "episode 1: rejected" in output
    after = store_files(store)
    changed = sorted(k for k in after if after[k] != before.get(k))
    ep_files = [k for k in changed if k.split("/")[0] in ("subtasks", "frames", "tokens", "annotate")]
    assert ep_files and all("episode_000002" in k for k in ep_files), changed
    assert verify_code(store) == 0
    sub = json.loads((store / "subtasks/chunk-000/episode_000002.json").read_text())
    assert sub["subtasks"][1]["start_frame"] == start + 1 and sub["subtasks"][1]["target"] == "yellow dish"
    assert json.loads((store / "manifest.json").read_text())["edits"]["rejected"] == [1]

    # One training step: the rejected episode is not trained on, and train_config.json says so.
    from typer.testing import CliRunner

    from sam3d.cli import app

    run = tmp_path / "run"
    res = CliRunner().invoke(
        app, ["train", "--cache", str(store), "--out", str(run), "--steps", "1", "--batch-size", "2"]
    )
    assert res.exit_code == 0, res.output
    config = json.loads((run / "train_config.json").read_text())["store"]
    assert config["episodes"] == [0, 2] and config["episodes_rejected"] == [1]
    # ... and the lerobot-train command samples the others only.
    res = CliRunner().invoke(
        app, ["train", "--cache", str(store), "--out", str(tmp_path / "lr"), "--print-lerobot-command"]
    )
    assert res.exit_code == 0 and "--dataset.episodes=[0,2]" in res.output, res.output
