"""`lift3d app` (flows/app.py): the page in headless Chromium (tests/browser.py) lifts the bundled photo with the tiny
preset while its progress moves, shows the Gaussians, the video and the downloads, takes the same photo again from
the cache, shows an error for a file that is not a photo and for a lift that fails and serves on, queues a second
request behind a running one, tells a third that it is busy (`--queue 1`) and stops a running lift, serves no file of
the workspace's run folders, and ends its lifts when it is killed; and the pieces the page is made of, as plain
functions."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from flows.app import VIEWER_FOCAL, VIEWER_ORBIT, VIEWER_WIDTH, checked_photo, usable_presets, viewer_ply
from lift_core.cameras import c2w_to_w2c, make_c2w
from lift_core.export import read_transforms_json, write_video
from lift_core.images import ImageError
from lift_core.splatting.gaussians import PLY_PROPERTIES, load_ply
from lift_core.splatting.render import render_pose
from tests.browser import Browser, require_chromium
from tests.test_viewer import free_port

REPO = Path(__file__).resolve().parent.parent


# --- the pieces, as plain functions ------------------------------------------------------------------------------

def test_the_presets_offered_are_those_this_machine_can_run_with_their_stand_ins_named():
    offered = dict((name, label) for label, name in usable_presets())
    assert list(offered) == ["tiny", "cpu-small"]            # paper and paper-viewcrafter need checkpoints
    assert offered["cpu-small"] == "cpu-small: weight-free stand-ins for generation, depth, matching"


def test_an_upload_is_checked_as_the_command_line_checks_an_image_and_kept_in_the_workspace(tmp_path, photo):
    upload = tmp_path / "gradio" / "holiday snap.png"
    upload.parent.mkdir()
    upload.write_bytes(photo.read_bytes())
    kept = checked_photo(str(upload), "tiny", tmp_path / "ws")
    assert kept.parent.parent == tmp_path / "ws" / "app" / "photos" and kept.name == "holiday_snap.png"
    assert kept.read_bytes() == photo.read_bytes()
    text = tmp_path / "gradio" / "notes.png"
    text.write_text("not a photo")
    with pytest.raises(ImageError, match=r"^notes.png: not a readable image .*pass a PNG or JPEG photo"):
        checked_photo(str(text), "tiny", tmp_path / "ws")
    small = tmp_path / "gradio" / "small.png"
    cv2.imwrite(str(small), np.zeros((20, 30, 3), np.uint8))
    with pytest.raises(ImageError, match="small.png: 30x20 is too small"):        # tiny's input.min_side is 32
        checked_photo(str(small), "tiny", tmp_path / "ws")
    assert sorted(p.name for p in (tmp_path / "ws" / "app" / "photos").rglob("*.png")) == ["holiday_snap.png"]


def test_a_port_in_use_is_refused_with_the_fix(capsys, tmp_path):
    from flows.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["app", "--port", str(port), "--workspace", str(tmp_path / "ws")]) == 2
    assert f"--port {port}: cannot listen there (Address already in use); choose another port" in \
        capsys.readouterr().err
    assert not (tmp_path / "ws").exists()                        # refused before anything was written


def test_a_webm_video_holds_the_frames_in_vp9(tmp_path):
    frames = np.stack([np.full((48, 64, 3), 30 * i, np.uint8) for i in range(6)])
    write_video(tmp_path / "loop.webm", frames, 8)
    capture = cv2.VideoCapture(str(tmp_path / "loop.webm"))
    fourcc = int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    read = []
    while (got := capture.read())[0]:
        read.append(got[1])
    assert fourcc.upper() == "VP90" and len(read) == 6
    assert abs(float(read[3].mean()) - 90) < 3                  # the fourth frame, not another
    with pytest.raises(ValueError, match="must be .mp4 or .webm"):
        write_video(tmp_path / "loop.avi", frames, 8)


@pytest.mark.slow
def test_the_viewer_opens_on_the_input_view(tiny_lift, tmp_path):
    """Gradio's splat viewer starts orbiting the origin at VIEWER_ORBIT with a focal length of VIEWER_FOCAL pixels
    (both read here off Gradio's own bundle of gsplat.js); from there the moved Gaussians look as the run's do from
    the input camera pulled back along its axis until the input's width fits the viewer's narrower view."""
    bundle = next((Path(__import__("gradio").__file__).parent / "templates" / "frontend" / "assets")
                  .glob("Canvas3DGS-*.js")).read_text()
    orbit = re.search(r"constructor\(e,t,n=([\d.]+),r=([\d.]+),i=([\d.]+),a=!0,o=new d\)", bundle)
    assert tuple(float(v) for v in orbit.groups()) == VIEWER_ORBIT
    assert re.search(r"this\._fx=([\d.]+),this\._fy=\1,", bundle).group(1) == f"{VIEWER_FOCAL:g}"

    run = tiny_lift["out"]
    c2w, K, W, H = read_transforms_json(run / "transforms.json")
    original, moved = load_ply(run / "gaussians.ply", sh_degree=0), load_ply(viewer_ply(run, tmp_path))
    width, height = VIEWER_WIDTH, 420
    K_viewer = np.array([[VIEWER_FOCAL, 0, width / 2], [0, VIEWER_FOCAL, height / 2], [0, 0, 1]])
    azimuth, elevation, radius = VIEWER_ORBIT
    position = radius * np.array([np.sin(azimuth) * np.cos(elevation), -np.sin(elevation),
                                  -np.cos(azimuth) * np.cos(elevation)])
    forward = -position / radius
    right = np.cross(forward, [0.0, -1.0, 0.0])                 # level: the world's up is -y
    right /= np.linalg.norm(right)
    start = make_c2w(np.stack([right, np.cross(forward, right), forward], axis=1), position)

    axis = c2w[0, :3, 2]
    depths = (original.means.double().numpy() - c2w[0, :3, 3]) @ axis
    back_off = (W / 2 / K[0, 0]) / (width / 2 / VIEWER_FOCAL)
    assert back_off > 1                                         # the tiny lift's view is wider than the viewer's
    pulled_back = c2w[0].copy()
    pulled_back[:3, 3] -= (back_off - 1) * np.median(depths[depths > 0]) * axis
    background = torch.zeros(3)

    def picture(g, pose):
        w2c = torch.as_tensor(c2w_to_w2c(pose), dtype=torch.float32)
        return render_pose(g, w2c, K_viewer, width, height, background, backend="torch").rgb.detach().numpy()

    seen, expected = picture(moved, start), picture(original, pulled_back)
    assert expected.std() > 0.05                               # a picture, not a blank
    # The same picture up to float32 rounding of the moved Gaussians; the few pixels beyond it are where a
    # Gaussian's alpha lies on the 1/255 cut and one render keeps it while the other skips it.
    difference = np.abs(seen - expected)
    assert np.quantile(difference, 0.999) < 1e-5 and difference.max() < 1 / 255


# --- the page in a browser ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def served(tmp_path_factory, child_env):
    """`lift3d app` on a free port with a workspace of its own, talking to this session's Prefect server; one request
    may wait behind the running lift (`--queue 1`)."""
    require_chromium()
    root = tmp_path_factory.mktemp("app")
    port = free_port()
    log = (root / "app.log").open("w")
    process = subprocess.Popen([sys.executable, "-m", "flows.cli", "app", "--port", str(port), "--workspace",
                                str(root / "ws"), "--queue", "1"], env=child_env, stdout=subprocess.PIPE, stderr=log, text=True,
                               cwd=REPO)
    first = process.stdout.readline()
    assert first.startswith(f"lift3d app: http://127.0.0.1:{port}"), (first, (root / "app.log").read_text())
    yield {"url": f"http://127.0.0.1:{port}/", "ws": root / "ws", "root": root, "process": process}
    if process.poll() is None:                  # the last test kills it
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 0, (root / "app.log").read_text()


@pytest.fixture(scope="module")
def page(served):
    opened = Page(served["url"])
    yield opened
    opened.close()


class Page(Browser):
    """The app's page in Chromium, with what a person does on it."""

    def __init__(self, url: str, height: int = 1400):
        super().__init__(1280, height)
        self.url = url
        self.fresh()

    def fresh(self) -> None:
        """Load the page anew (a new session: nothing shown, the software-rendered splats of a result gone)."""
        self.open(self.url)
        self.wait_for("document.querySelector('#photo input[type=file]')", 120)

    def upload(self, path: Path, preview: bool = True) -> None:
        """Drop `path` on the photo box (the file input behind it) and wait until it is uploaded and, with
        `preview`, until the page shows it as the lift reads it (a new preview)."""
        self.evaluate("document.querySelectorAll('.toast-close').forEach(b => b.click())")
        before = self.evaluate("document.querySelector('#shown img') && document.querySelector('#shown img').src")
        if self.evaluate("Boolean(document.querySelector('#photo button[aria-label=Clear]'))"):
            self.press("#photo button[aria-label=Clear]")              # the box holds the last photo: empty it
        self.wait_for("document.querySelector('#photo input[type=file]') && !document.querySelector('#shown img')",
                      30)
        root = self.call("DOM.getDocument", depth=-1, pierce=True)["root"]["nodeId"]
        node = self.call("DOM.querySelector", nodeId=root, selector="#photo input[type=file]")["nodeId"]
        self.call("DOM.setFileInputFiles", files=[str(path)], nodeId=node)
        if preview:
            self.wait_for(f"document.querySelector('#shown img') && document.querySelector('#shown img').src !== "
                          f"{json.dumps(before)} && !document.querySelector('#photo').innerText.includes('Uploading')",
                          60)

    def press(self, selector: str) -> None:
        """A real mouse click on the middle of `selector`, once the page shows it."""
        self.wait_for(f"document.querySelector('{selector}')", 30)
        x, y = self.evaluate(f"(() => {{ const r = document.querySelector('{selector}').getBoundingClientRect(); "
                             "return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        self.click(int(x), int(y))

    def choose(self, preset: str) -> None:
        """Open the preset list with the mouse and pick `preset`."""
        self.wait_for("document.querySelector('#preset input')", 30)
        if self.evaluate(f"document.querySelector('#preset input').value.startsWith('{preset}:')"):
            return
        deadline = time.monotonic() + 30
        while not self.evaluate("document.querySelectorAll('[role=option]').length"):
            if time.monotonic() > deadline:
                raise AssertionError("the preset list did not open")
            self.press("#preset input")
            time.sleep(0.5)
        self.evaluate(f"[...document.querySelectorAll('[role=option]')].find(o => o.innerText.split('\\n').pop()"
                      f".startsWith('{preset}:')).dispatchEvent(new MouseEvent('mousedown', {{bubbles: true}}))")
        self.wait_for(f"document.querySelector('#preset input').value.startsWith('{preset}:')", 10)

    def progress(self) -> tuple[str, list[tuple[str, int, int]]]:
        """(the progress block's note, [(stage, done, total)] of its rows)."""
        return tuple(self.evaluate("""(() => {
            const block = document.querySelector('#lift-progress');
            if (!block) return ['', []];
            return [block.querySelector('p').innerText, [...block.querySelectorAll('tr')].map(
                tr => [tr.dataset.stage, tr.querySelector('progress').value, tr.querySelector('progress').max])];
        })()"""))

    def note(self) -> str:
        return self.progress()[0]

    def toast(self) -> str:
        return self.evaluate("[...document.querySelectorAll('.toast-body')].map(e => e.innerText).join(' | ')")

    def downloads(self) -> dict[str, str]:
        return dict(self.evaluate("[...document.querySelectorAll('#downloads a')].map(a => [a.download, a.href])"))

    def lift(self, until, timeout: float = 300) -> list:
        """Press Lift; return the progress seen (each change) until `until(note)` holds."""
        self.press("#lift")
        seen, deadline = [], time.monotonic() + timeout
        while time.monotonic() < deadline:
            now = self.progress()
            if not seen or now != seen[-1]:
                seen.append(now)
            if until(now[0]):
                return seen
            time.sleep(0.2)
        raise AssertionError(f"the page did not get there in {timeout} s; it shows {seen[-1:]} {self.toast()}")


def done(note: str) -> bool:
    return note.startswith("done")


@pytest.mark.slow
def test_a_photo_lifts_on_the_page_with_its_progress_gaussians_video_and_downloads(page, served, photo):
    page.upload(photo)
    assert list((served["ws"] / "app" / "uploads").rglob("coffee.png"))    # Gradio's upload, in the workspace
    page.choose("tiny")
    seen = page.lift(done)

    # the progress moved: stages appeared and advanced before the lift ended, and all of them ended
    running = [rows for note, rows in seen if note.startswith("lifting")]
    work = [sum(d for _, d, _ in rows) for rows in running]
    assert len(set(work)) >= 3 and work == sorted(work), work
    assert any(d < t for rows in running for _, d, t in rows)
    final = seen[-1][1]
    assert {"clips", "training", "video"} <= {s for s, _, _ in final} and all(d == t for _, d, t in final)

    # the Gaussians in the 3D canvas, drawn: the canvas is black until the splats are (its inside, off its corners)
    page.wait_for("document.querySelector('#model canvas')", 60)
    x, y, w, h = page.evaluate("(() => { const r = document.querySelector('#model canvas').getBoundingClientRect(); "
                               "return [r.x, r.y, r.width, r.height].map(Math.round); })()")
    deadline, lit = time.monotonic() + 60, 0.0
    while time.monotonic() < deadline and lit < 0.5:
        time.sleep(0.5)
        canvas = page.screenshot()[y + 10:y + h - 10, x + 10:x + w - 10]
        lit = float((canvas.max(axis=2) > 40).mean())
    assert lit >= 0.5 and canvas.std() > 10, lit                # most of it drawn, and not in one colour

    # the video plays: the run's 8 frames at 8 fps (configs/tiny.yaml)
    page.wait_for("document.querySelector('#video video') && document.querySelector('#video video').duration > 0",
                  60)
    assert abs(page.evaluate("document.querySelector('#video video').duration") - 1.0) < 0.2

    # the downloads: the run's own files, served from the app's folder; the PLY a 3DGS PLY
    links, (run,) = page.downloads(), list((served["ws"] / "runs").iterdir())
    assert set(links) == {"gaussians.ply", "gaussians.splat", "report.html", f"{run.name}-colmap.zip"}
    assert all(f"file={served['ws'] / 'app'}/" in link for link in links.values()), links
    ply = urllib.request.urlopen(links["gaussians.ply"], timeout=30).read()
    assert ply == (run / "gaussians.ply").read_bytes()
    header = ply[:ply.index(b"end_header")].decode().splitlines()
    assert [line.split()[-1] for line in header if line.startswith("property")] == list(PLY_PROPERTIES)
    assert f"element vertex {len(load_ply(run / 'gaussians.ply'))}" in header
    assert urllib.request.urlopen(links["report.html"], timeout=30).read() == (run / "report.html").read_bytes()

    # the run folder itself is not served: only what the page showed, from the app's folder
    outside = links["gaussians.ply"].partition("file=")[0] + f"file={run / 'gaussians.ply'}"
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(outside, timeout=30)
    assert refused.value.code in (403, 404)

    # every stage computed (the same photo and preset again come from the cache: the queued visitor's lift in the
    # next test)
    assert re.search(r"; 0 of \d+ stages from the workspace's cache \(computed: input, clip left, ", seen[-1][0])


@pytest.mark.slow
def test_errors_show_and_the_app_serves_on_a_second_request_waits_its_turn_and_stop_ends_a_lift(page, served,
                                                                                               photo, tmp_path):
    page.fresh()
    notes = tmp_path / "notes.txt"
    notes.write_text("a shopping list")
    page.upload(notes, preview=False)
    page.wait_for("document.querySelector('.toast-body')", 30)
    assert "Invalid file type: notes.txt" in page.toast()

    disguised = tmp_path / "holiday.png"                            # text behind an image's name
    disguised.write_text("a shopping list")
    page.upload(disguised, preview=False)
    page.wait_for("document.querySelector('.toast-body') && document.querySelector('.toast-body').innerText"
                  ".includes('holiday.png')", 30)
    assert "holiday.png: not a readable image (or a corrupt one); pass a PNG or JPEG photo" in page.toast()
    assert not (served["ws"] / "app" / "photos").exists() or not list((served["ws"] / "app" / "photos")
                                                                      .rglob("holiday.png"))

    grey = tmp_path / "grey.png"                                    # a photo with nothing to match
    cv2.imwrite(str(grey), np.full((96, 128, 3), 128, np.uint8))
    page.upload(grey)
    page.choose("tiny")
    page.lift(lambda note: note.startswith("failed"), timeout=120)
    assert "MatchingError" in page.note()
    page.wait_for("document.querySelector('.toast-body') && document.querySelector('.toast-body').innerText"
                  ".includes('the lift failed: MatchingError')", 30)

    # The app serves on: the next lift runs (a photo the workspace has not lifted), a second visitor's request waits
    # its turn behind it, Stop ends it, and the queue then serves the waiting request.
    page.fresh()
    mirrored = tmp_path / "mirrored.png"                            # a photo the workspace has not lifted
    cv2.imwrite(str(mirrored), cv2.imread(str(photo))[:, ::-1])
    page.upload(mirrored)
    page.choose("cpu-small")
    page.lift(lambda note: note.startswith("lifting") and page.progress()[1], timeout=120)

    other = Page(served["url"])                                      # a second visitor, while that lift runs
    try:
        other.upload(photo)
        other.choose("tiny")
        other.press("#lift")
        other.wait_for("document.querySelector('#progress').innerText.includes('queue: 1/1')", 30)  # its place
        assert page.note().startswith("lifting") and not other.note()

        third = Page(served["url"])                                  # the queue (`--queue 1`) is full: told so
        try:
            deadline = time.monotonic() + 60
            while True:             # a press before the page has wired its button (a loaded machine) is lost:
                third.press("#lift")                                     # a person presses again
                try:
                    third.wait_for("document.body.innerText.includes('currently busy')", 10)
                    break
                except AssertionError:
                    if time.monotonic() > deadline:
                        raise AssertionError(third.evaluate("document.body.innerText")[-800:]) from None
            assert not third.note()
        finally:
            third.close()

        page.press("#stop")
        pressed = time.monotonic()
        page.wait_for("document.querySelector('#lift-progress p') && document.querySelector('#lift-progress p')"
                      ".innerText.startsWith('stopped')", 60)
        assert time.monotonic() - pressed < 15
        assert "finished stages are kept" in page.note()

        other.wait_for("document.querySelector('#lift-progress p') && document.querySelector('#lift-progress p')"
                       ".innerText.startsWith('done')", 120)               # the queue moved on to it
        # the photo and preset the first test lifted, on a new page: every stage from the workspace's cache
        assert re.search(r"; (\d+) of \1 stages from the workspace's cache$", other.note()), other.note()
    finally:
        other.close()


def children(pid: int) -> set[int]:
    """The pids of the processes `pid` started (Linux: /proc's children lists of its threads)."""
    found = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        found |= {int(c) for c in (task / "children").read_text().split()}
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_a_killed_app_ends_its_running_lift(page, served, photo):
    """SIGKILL, which the app cannot handle: its running lift child (following the app through LIFT3D_PARENT) stops
    within seconds. The app talks to the test run's Prefect server here, so its one child is the lift; a killed
    command's own temporary server ending: tests/test_processes.py."""
    page.fresh()
    page.upload(photo)
    page.choose("cpu-small")
    page.lift(lambda note: note.startswith("lifting") and page.progress()[1], timeout=120)
    app = served["process"]
    lifts = children(app.pid)
    assert len(lifts) == 1 and all("lift" in Path(f"/proc/{p}/cmdline").read_text() for p in lifts), lifts
    app.kill()
    app.wait(timeout=30)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(alive(p) for p in lifts):
        time.sleep(0.2)
    assert not any(alive(p) for p in lifts), "the lift outlived the killed app"
