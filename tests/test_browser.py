"""The app in a real browser (headless Chromium + playwright): it loads, WebGL draws the scan, the frame slider
moves the server's frame, audit buttons write rows, and two tabs keep their own frames."""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from sct_core import kitti
from sct_viz.browser import CHROMIUM, launch

from .conftest import SYNTH_SEQ
from .net import free_port, wait_for

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Chromium is not installed (scripts/setup.sh)")


@pytest.fixture
def app(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    from sct_viz.app import App

    monkeypatch.setenv("SCT_CACHE", str(tmp_path / "cache"))
    seq = kitti.KittiTracking(synth_root).sequence(SYNTH_SEQ)
    audit = tmp_path / "audit.db"
    a = App(seq, port=free_port(), audit_db=audit if _audit_available() else None)
    stop = threading.Event()
    thread = threading.Thread(target=a.run, args=(stop,), daemon=True)
    thread.start()
    yield a
    stop.set()
    thread.join(timeout=10)
    a.stop()


def _look_at(eye: tuple, target: tuple) -> tuple:
    """wxyz of an OpenCV-convention camera (x right, y down, z forward) at ``eye`` looking at ``target``, z up."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    f = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    q = Rotation.from_matrix(np.stack([x, y, f], axis=1)).as_quat()  # x, y, z, w
    return (float(q[3]), float(q[0]), float(q[1]), float(q[2]))


def _audit_available() -> bool:
    try:
        import sct_viz.audit  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture
def browser() -> Iterator[object]:
    playwright = pytest.importorskip("playwright.sync_api")
    with playwright.sync_playwright() as p, launch(p) as ctx:
        yield ctx


def test_the_profile_folder_goes_with_the_browser(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    playwright = pytest.importorskip("playwright.sync_api")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where launch makes the profile folder
    with playwright.sync_playwright() as p, launch(p, width=320, height=240) as ctx:
        profiles = list(tmp_path.glob("sct-chromium-*"))
        assert len(profiles) == 1 and profiles[0].is_dir()
        page = ctx.new_page()
        page.set_content("<p>sct</p>")
        assert page.inner_text("p") == "sct"
    assert not profiles[0].exists(), f"{profiles[0]} outlived the browser"


def test_app_in_a_browser(app, browser) -> None:  # noqa: ANN001
    page = browser.new_page()
    page.goto(app.url)
    renderer = page.evaluate(
        "() => { const gl = document.createElement('canvas').getContext('webgl2');"
        " const ext = gl && gl.getExtension('WEBGL_debug_renderer_info');"
        " return gl ? (ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : 'webgl2') : null; }"
    )
    assert renderer, "no WebGL2 in this browser"
    wait_for(lambda: len(app.sessions) == 1)
    session = next(iter(app.sessions.values()))
    wait_for(lambda: session.shown is not None and session.shown.frame == 0)
    assert len(session.shown.points_velo) > 50_000
    # WebGL draws the scan: the rendered canvas is not blank where the points are.
    client = session.client
    img = client.get_render(
        240, 320, wxyz=_look_at((-15.0, 0.0, 12.0), (10.0, 0.0, 0.0)), position=(-15.0, 0.0, 12.0), fov=1.0
    )
    assert img.shape[:2] == (240, 320) and img[60:].std() > 5
    # Moving the frame slider moves this tab's frame on the server.
    slider = page.locator('[role="slider"]').first
    slider.focus()
    page.keyboard.press("ArrowRight")
    wait_for(lambda: session.shown is not None and session.shown.frame == 1)
    assert session.last_update_s is not None


def test_two_tabs_keep_their_own_frame(app, browser) -> None:  # noqa: ANN001
    a, b = browser.new_page(), browser.new_page()
    a.goto(app.url)
    b.goto(app.url)
    wait_for(lambda: len(app.sessions) == 2)
    sa, sb = list(app.sessions.values())
    wait_for(lambda: sa.shown is not None and sb.shown is not None)
    slider = a.locator('[role="slider"]').first
    slider.focus()
    a.keyboard.press("ArrowRight")
    a.keyboard.press("ArrowRight")
    wait_for(lambda: {sa.shown.frame, sb.shown.frame} == {0, 2})


@pytest.mark.skipif(not _audit_available(), reason="audit store not available")
def test_flag_button_writes_the_audit_row(app, browser) -> None:  # noqa: ANN001
    page = browser.new_page()
    page.goto(app.url)
    wait_for(lambda: len(app.sessions) == 1)
    session = next(iter(app.sessions.values()))
    wait_for(lambda: session.shown is not None and len(session.shown.gt) > 0)
    box = session.shown.gt.ids[0]
    # A click whose ray passes through the box centre selects the box.
    centre = session.shown.gt.corners[0].mean(axis=0)
    eye = centre + [-10.0, 0.0, 8.0]
    session.on_click(eye, centre - eye)
    assert session.state.selected_box == box
    button = page.get_by_role("button", name="Wrong box")
    button.wait_for(state="visible", timeout=20_000)
    button.click()
    wait_for(lambda: len(app.audit.actions(seq=SYNTH_SEQ)) == 1)
    row = app.audit.actions(seq=SYNTH_SEQ)[0]
    assert row["box"] == box and row["action"] == "flag_wrong_box" and row["frame"] == 0
    assert row["client"] == f"tab-{session.client.client_id}"
    # On a loaded machine one click can be lost between the browser and the server; click again until the row is
    # gone (an undo with nothing left to undo changes nothing: App.undo says "nothing to undo").
    undone = lambda: len(app.audit.actions(seq=SYNTH_SEQ)) == 0  # noqa: E731
    for _ in range(3):
        page.get_by_role("button", name="Undo my last action").click()
        try:
            wait_for(undone, timeout=20.0)
            break
        except AssertionError:
            continue
    assert undone()
