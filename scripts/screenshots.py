"""The README's screenshots, made by the project itself: the browser app in headless Chromium, and a report page
rendered by ``sct-viz render`` (Open3D, CPU) then opened in the same browser.

    .venv/bin/python scripts/screenshots.py [--seq 0010] [--frame 12] [--out docs/img]

Uses the embedded default data set (or ``$SCT_KITTI_ROOT``) and the checkpoint shipped in ``assets/``.
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time
from pathlib import Path

from sct_core import kitti
from sct_core.data import cache_dir, ensure_sequences, resolve_root
from sct_core.prepare import PreparedSequence
from sct_viz import DEFAULT_CHECKPOINT
from sct_viz.browser import launch


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: object, what: str, timeout: float = 120.0) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.2)
    raise TimeoutError(f"timed out waiting for {what}")


def app_screenshot(seq: kitti.TrackingSequence, prepared: PreparedSequence, frame: int, out: Path) -> None:
    """The app at ``frame`` with GT and predictions, seen from behind and above the ego car."""
    from playwright.sync_api import sync_playwright

    from sct_viz.app import App
    from sct_viz.sources import Sources

    checkpoint = DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None
    with tempfile.TemporaryDirectory() as tmp:
        app = App(
            seq, port=_free_port(), sources=Sources(seq, prepared, None, checkpoint, None), audit_db=Path(tmp) / "a.db"
        )
        stop = threading.Event()
        thread = threading.Thread(target=app.run, args=(stop,), daemon=True)
        thread.start()
        try:
            with sync_playwright() as p, launch(p, width=1600, height=1000) as ctx:
                page = ctx.new_page()
                page.goto(app.url)
                _wait(lambda: len(app.sessions) == 1, "the browser tab")
                session = next(iter(app.sessions.values()))
                _wait(lambda: session.shown is not None, "the first frame")
                session.request(frame, move_slider=True)
                _wait(lambda: session.shown is not None and session.shown.frame == frame, f"frame {frame}")
                session.client.camera.position = (-14.0, 0.0, 11.0)
                session.client.camera.look_at = (14.0, 0.0, 0.0)
                # The "software WebGL" notice is about this headless browser, not about the app.
                page.add_style_tag(content=".mantine-Notifications-root, .mantine-Notification-root {display: none}")
                time.sleep(4.0)  # let the browser draw the new camera and the GUI settle
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out))
        finally:
            stop.set()
            thread.join(timeout=10)
            app.stop()


def report_screenshot(root: Path, seq_name: str, frame: int, out: Path) -> None:
    """A three-frame report rendered by the project's Open3D renderer, opened in headless Chromium."""
    from playwright.sync_api import sync_playwright

    from sct_viz.report import run_render

    checkpoint = DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report"
        run_render(root, seq_name, (frame, frame + 3, 1), report, checkpoint=checkpoint, progress=False)
        with sync_playwright() as p, launch(p, width=1400, height=1800) as ctx:
            page = ctx.new_page()
            page.goto((report / "index.html").as_uri())
            page.wait_for_load_state("load")
            time.sleep(1.0)
            page.screenshot(path=str(out))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seq", default="0010")
    parser.add_argument("--frame", type=int, default=12)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "img")
    args = parser.parse_args()
    data_root = ensure_sequences(resolve_root(None), [args.seq])
    seq = kitti.KittiTracking(data_root.path).sequence(args.seq)
    prepared = PreparedSequence(seq, cache_dir(data_root.path) / "training" / args.seq)
    app_screenshot(seq, prepared, args.frame, args.out / "app.png")
    report_screenshot(data_root.path, args.seq, args.frame, args.out / "report.png")
    print(f"wrote {args.out / 'app.png'} and {args.out / 'report.png'}")


if __name__ == "__main__":
    main()
