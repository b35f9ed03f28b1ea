"""Load test of the browser app: several headless Chromium clients (one browser context each) step frames and write
audit actions at once for a while; afterwards every action must be a row of the audit database (read back from the
file), with no server-side exception logged and no console error or page error in any browser.

Timed under that load: ``switch_ms``, on the server, from a frame request reaching the server (the GUI callback) to
the new frame's scene pushed, waiting behind other tabs in the update loop included (``Session.switch_s``); and
``step_roundtrip_ms``, from the key press or button press to the step seen: on the page (the new frame's counts
shown; ``--pace page``, the default) or on the server (the frame pushed; ``--pace server``).

Prints a ``{"machine": ...}`` line, then one JSON summary line, then a one-line human summary; exits 1 when an
action is missing or wrong in the database, or anything errored.

    .venv/bin/python benchmarks/bench_viewer_load.py [--clients 4] [--seconds 60] [--root R] [--seq 0010]
        [--pace page|server] [--work DIR]

Every layer is on, as in ``bench_viewer.py``: predictions and pseudo-GT traces are written first (untrained tiny
model) for the frames the clients visit, into ``--work`` (reused when it already holds them; default: a temporary
folder). ``--synth-frames N`` generates a fresh N-frame synthetic sequence instead of using ``--root``.

Each client, until the time is up: steps one frame (arrow key on the frame slider, the Next / Prev buttons, Home at
the end of the range) and waits until the step is seen (``--pace``); then takes 0-2 audit actions, each on a box
picked in the Box dropdown of its page (which must show the frame first): a flag, accept or reject button of the
box's layer, an undo, or a note (text typed into the Note field). It waits for the app's confirmation ("saved #N
...") after each action, as a person would before the next. The client pauses 100 ms between typing a note and
pressing "Save note": viser's browser client sends GUI messages through one 50 ms throttle that keeps only the
latest pending message, so a third input within 50 ms replaces the second (a person cannot type and then reach a
button that fast).

On a CPU-only machine the browsers are the bottleneck: each page draws the 140k-point scan in software WebGL
(SwiftShader), about 1 s per new frame for one page on two cores, and the four pages share those cores with the
server. ``--pace server`` steps without waiting for that, so the server sees more concurrent switches than people
in such browsers could cause.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import io
import logging
import random
import re
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a plain script from anywhere, without installing the package
    sys.path.insert(0, str(REPO))

from sct_core import kitti  # noqa: E402
from sct_viz.app import AUDIT_BUTTONS, App, Session  # noqa: E402
from sct_viz.browser import CHROMIUM, HEADLESS_ARGS  # noqa: E402
from sct_viz.sources import Sources  # noqa: E402

#: Notes typed by the clients: SQL metacharacters, quotes, markdown and non-ASCII text must be stored verbatim.
NOTE_TEXTS = (
    "'); DROP TABLE actions; --",
    'box "too long" by ~0.5 m; see `frame` **now**',
    "Überholspur: Fußgänger verdeckt ✓ 歩行者",
    "50% occluded \\ backslash / slash",
)
STDERR_MARKERS = ("Traceback (most recent call last)", "Task failed with exception", "Callback failed with exception")
WAIT_S = 30.0  # longest wait for one step or action to show in the page before the client calls it an error
CONNECT_S = 180.0  # longest wait for a page to load and connect (not timed: the pages already open render meanwhile)
FILL_TO_CLICK_S = 0.1  # see the module docstring (viser's client-side GUI message throttle)
# Buttons are pressed with the keyboard (focus, Enter): a mouse click needs playwright's actionability wait (the
# element stable over two animation frames), seconds in a page whose software WebGL frames take 400 ms, and a forced
# click lands on whatever moved under its coordinates (the audit buttons appear and shift the panel).
# Each page renders the scan continuously in software WebGL (SwiftShader): an idle 1400 x 900 page takes about 0.6 of
# a core, 1024 x 720 less. The browsers share the server's machine here, unlike real auditors' browsers.
VIEWPORT = (1024, 720)
ACTIONS_PER_STEP = (0, 1, 1, 2)  # audit actions after each frame step, drawn uniformly


# ----------------------------------------------------------------------------------------------- error capture
class _StderrTee(io.TextIOBase):
    """Passes writes through to the real stderr and keeps a copy: viser prints callback exceptions there."""

    def __init__(self, inner: object) -> None:
        self.inner = inner
        self.text: list[str] = []
        self.lock = threading.Lock()

    def write(self, s: str) -> int:
        with self.lock:
            self.text.append(s)
        return self.inner.write(s)  # type: ignore[attr-defined]

    def flush(self) -> None:
        self.inner.flush()  # type: ignore[attr-defined]

    def excerpts(self) -> list[str]:
        text = "".join(self.text)
        out = []
        for marker in STDERR_MARKERS:
            for m in re.finditer(re.escape(marker), text):
                out.append(text[m.start() : m.start() + 1500])
        return out


class _Collect(logging.Handler):
    def __init__(self, sink: list[str]) -> None:
        super().__init__(logging.ERROR)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        text = f"log {record.name} {record.levelname}: {record.getMessage()}"
        if record.exc_info:
            import traceback

            text += "\n" + "".join(traceback.format_exception(*record.exc_info))[-1500:]
        self.sink.append(text)


@contextlib.contextmanager
def capture_errors() -> Iterator[list[str]]:
    """Collect server-side errors while the block runs: ERROR log records (any logger: the app, websockets,
    asyncio), exceptions ending a thread, and tracebacks printed to stderr (viser's callback pool). The list is
    complete once the block has exited."""
    errors: list[str] = []
    handler = _Collect(errors)
    root = logging.getLogger()
    root.addHandler(handler)
    previous_hook = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        errors.append(f"thread {getattr(args.thread, 'name', '?')}: {args.exc_type.__name__}: {args.exc_value}")
        previous_hook(args)

    threading.excepthook = hook
    tee = _StderrTee(sys.stderr)
    sys.stderr = tee
    try:
        yield errors
    finally:
        sys.stderr = tee.inner  # type: ignore[assignment]
        threading.excepthook = previous_hook
        root.removeHandler(handler)
        errors.extend(f"stderr: {e}" for e in tee.excerpts())


# ------------------------------------------------------------------------------------------------------ clients
@dataclass
class Client:
    """One browser context driving one tab, and what it did."""

    name: str
    page: object
    session: Session
    rng: random.Random
    frame: int = 0
    pace: str = "page"  # the next input once the page shows the frame, or ("server") once the server pushed it
    steps: int = 0
    roundtrip_s: list[float] = field(default_factory=list)  # from the key press or click to the step seen (pace)
    issued: list[dict] = field(default_factory=list)  # one per recorded action: the expected row
    undos: int = 0
    errors: list[str] = field(default_factory=list)
    browser_errors: list[str] = field(default_factory=list)

    @property
    def tab(self) -> str:
        return f"tab-{self.session.client.client_id}"  # type: ignore[attr-defined]


async def _until(predicate: object, timeout: float = WAIT_S, poll: float = 0.02) -> bool:
    end = time.perf_counter() + timeout
    while time.perf_counter() < end:
        if await predicate():  # type: ignore[operator]
            return True
        await asyncio.sleep(poll)
    return False


async def _press(page: object, button: object) -> None:
    await button.focus()  # type: ignore[attr-defined]
    await page.keyboard.press("Enter")  # type: ignore[attr-defined]


def _note_input(page: object) -> object:
    """The Note text field: found from its label, which viser does not tie to the input (no matching id)."""
    label = page.locator("label").filter(has_text=re.compile(r"^Note$"))  # type: ignore[attr-defined]
    return label.locator("xpath=ancestor::div[.//input][1]//input").first


async def _frame_shown(page: object, frame: int, timeout: float = WAIT_S) -> bool:
    """Wait until the page's counts line says ``frame N · ...`` (drawn by the server's update of that frame)."""
    try:
        await page.get_by_text(f"frame {frame} · ").first.wait_for(state="visible", timeout=timeout * 1e3)  # type: ignore[attr-defined]
    except Exception:
        return False
    return True


async def _step(c: Client, frames: list[int]) -> None:
    page = c.page
    i = frames.index(c.frame)
    roll = c.rng.random()
    t0 = time.perf_counter()
    if i == len(frames) - 1:
        target = frames[0]
        await page.locator('[role="slider"]').first.focus()  # type: ignore[attr-defined]
        await page.keyboard.press("Home")  # type: ignore[attr-defined]
    elif roll < 0.45:
        target = frames[i + 1]
        await page.locator('[role="slider"]').first.focus()  # type: ignore[attr-defined]
        await page.keyboard.press("ArrowRight")  # type: ignore[attr-defined]
    elif roll < 0.85 or i == 0:
        target = frames[i + 1]
        await _press(page, page.get_by_role("button", name="Next ▶", exact=True))
    else:  # a step back: the frame was not prefetched
        target = frames[i - 1]
        await _press(page, page.get_by_role("button", name="◀ Prev", exact=True))
    if c.pace == "server":

        async def pushed() -> bool:
            return c.session.shown is not None and c.session.shown.frame == target

        seen = await _until(pushed, poll=0.005)
    else:
        seen = await _frame_shown(page, target)
    if seen:
        c.roundtrip_s.append(time.perf_counter() - t0)
        c.frame, c.steps = target, c.steps + 1
    else:
        shown = c.session.shown.frame if c.session.shown is not None else None
        c.errors.append(f"{c.name}: frame {target} not shown within {WAIT_S:.0f} s (server shows {shown})")
        if shown in frames:
            c.frame = shown


async def _confirmation(c: Client, before: str, timeout: float = WAIT_S) -> str | None:
    """The audit line's new text once it differs from ``before`` (the app's reply to an audit action)."""
    loc = c.page.get_by_text(re.compile(r"^(saved #|undone #|nothing to undo|select a box first|no audit)"))  # type: ignore[attr-defined]
    found: list[str] = []

    async def changed() -> bool:
        texts = await loc.all_inner_texts()
        if texts and texts[0] != before:
            found.append(texts[0])
            return True
        return False

    return found[0] if await _until(changed, timeout) else None


async def _audit_text(c: Client) -> str:
    loc = c.page.get_by_text(re.compile(r"^(saved #|undone #|nothing to undo|select a box first|no audit)"))  # type: ignore[attr-defined]
    texts = await loc.all_inner_texts()
    return texts[0] if texts else ""


async def _pick_box(c: Client) -> str | None:
    """Open the Box dropdown and click one of its boxes; returns the box id once the server has selected it (its
    layer's audit buttons show), None when this frame has no box."""
    page = c.page
    if c.pace == "server" and not await _frame_shown(page, c.frame):  # the page may be frames behind the server
        c.errors.append(f"{c.name}: frame {c.frame} not shown within {WAIT_S:.0f} s")
        return None
    await page.get_by_label("Box", exact=True).click()  # type: ignore[attr-defined]
    options = page.get_by_role("option")  # type: ignore[attr-defined]
    try:
        await options.first.wait_for(state="visible", timeout=WAIT_S * 1e3)
    except Exception:
        c.errors.append(f"{c.name}: the Box dropdown did not open on frame {c.frame}")
        return None
    texts = [t for t in await options.all_inner_texts() if t.strip() != "-" and t.split(":")[0] in AUDIT_BUTTONS]
    if not texts:
        await page.keyboard.press("Escape")  # type: ignore[attr-defined]
        return None
    text = c.rng.choice(texts)
    await options.filter(
        has_text=re.compile(f"^{re.escape(text)}$")
    ).first.click()  # a real click: the list may still be moving
    box = text.split(" ")[0]
    label = AUDIT_BUTTONS[box.split(":")[0]][0][0]
    try:
        await page.get_by_role("button", name=label, exact=True).first.wait_for(state="visible", timeout=WAIT_S * 1e3)  # type: ignore[attr-defined]
    except Exception:
        sel = c.session.state.selected_box
        c.errors.append(f"{c.name}: picked {box} on frame {c.frame}, its buttons never showed (server: {sel})")
        return None
    return box


async def _act(c: Client, seq: str) -> None:
    page = c.page
    live = [a for a in c.issued if not a["undone"]]
    if live and c.rng.random() < 0.1:  # undo: the client's latest live action becomes undone
        before = await _audit_text(c)
        await _press(page, page.get_by_role("button", name="Undo my last action", exact=True))
        reply = await _confirmation(c, before)
        live[-1]["undone"] = True
        c.undos += 1
        if reply is None or not reply.startswith("undone #"):
            c.errors.append(f"{c.name}: undo got {reply!r}")
        return
    box = await _pick_box(c)
    if box is None:
        return
    layer = box.split(":")[0]
    before = await _audit_text(c)
    if c.rng.random() < 0.25:
        action, note = "note", c.rng.choice(NOTE_TEXTS) + f" [{c.name} {len(c.issued)}]"
        await _note_input(page).fill(note)
        await asyncio.sleep(FILL_TO_CLICK_S)
        await _press(page, page.get_by_role("button", name="Save note", exact=True))
    else:
        label, action = c.rng.choice(AUDIT_BUTTONS[layer])
        note = ""
        await _press(page, page.get_by_role("button", name=label, exact=True).first)
    expected = {"seq": seq, "frame": c.frame, "box": box, "action": action, "note": note, "client": c.tab}
    c.issued.append({**expected, "id": None, "undone": False})
    reply = await _confirmation(c, before)
    m = re.match(r"saved #(\d+): (\S+) on (\S+)", reply or "")
    if m is None or m.group(2) != action or m.group(3) != box:
        c.errors.append(f"{c.name}: {action} on {box} (frame {c.frame}) got the reply {reply!r}")
    else:
        c.issued[-1]["id"] = int(m.group(1))


AT_LEAST_S = 120.0
"""Most seconds a client goes on past its run's end to reach its ``at_least`` steps and actions."""


async def _client_loop(
    c: Client, frames: list[int], seq: str, deadline: float, actions: tuple[int, ...], at_least: int = 0
) -> None:
    """Steps and audit actions until ``deadline``, and past it until the client has taken ``at_least`` steps and
    issued as many actions (at most :data:`AT_LEAST_S` more seconds): on a slow machine the run still goes through
    the audit path."""
    cap = deadline + (AT_LEAST_S if at_least else 0.0)

    def more() -> bool:
        now = time.perf_counter()
        return now < deadline or (now < cap and (c.steps < at_least or len(c.issued) < at_least))

    while more():
        try:
            await _step(c, frames)
            for _ in range(c.rng.choice(actions)):
                if not more():
                    break
                await _act(c, seq)
        except Exception as exc:  # a playwright timeout: an error of this run, but the other clients go on
            c.errors.append(f"{c.name} on frame {c.frame}: {type(exc).__name__}: {str(exc).splitlines()[0][:300]}")
            with contextlib.suppress(Exception):
                await c.page.keyboard.press("Escape")  # type: ignore[attr-defined]
            if c.session.shown is not None and c.session.shown.frame in frames:
                c.frame = c.session.shown.frame


async def _connect(app: App, context: object, name: str, rng: random.Random) -> Client:
    context.set_default_timeout(WAIT_S * 1e3)  # type: ignore[attr-defined]
    page = await context.new_page()  # type: ignore[attr-defined]
    browser_errors: list[str] = []
    page.on("console", lambda m: m.type == "error" and browser_errors.append(f"{name} console: {m.text[:500]}"))
    page.on("pageerror", lambda e: browser_errors.append(f"{name} page error: {e}"))
    page.on("crash", lambda _p: browser_errors.append(f"{name}: page crashed"))
    before = set(app.sessions)
    await page.goto(app.url, timeout=CONNECT_S * 1e3)
    renderer = await page.evaluate(
        "() => { const gl = document.createElement('canvas').getContext('webgl2'); return gl ? 'webgl2' : null; }"
    )
    if not renderer:
        raise RuntimeError("no WebGL2 in headless Chromium: viser's GUI would never show")

    async def connected() -> bool:
        return bool(set(app.sessions) - before)

    if not await _until(connected, CONNECT_S):
        raise RuntimeError(f"{name}: no session on the server after {CONNECT_S:.0f} s")
    session = app.sessions[min(set(app.sessions) - before)]
    first = app.sources.frames[0]
    if not await _frame_shown(page, first, CONNECT_S):
        raise RuntimeError(f"{name}: frame {first} never showed")
    c = Client(name, page, session, rng, frame=first)
    c.browser_errors = browser_errors
    return c


async def drive(
    app: App,
    clients: int,
    seconds: float,
    last_frame: int | None,
    seed: int,
    actions: tuple[int, ...] = ACTIONS_PER_STEP,
    pace: str = "page",
    viewport: tuple[int, int] = VIEWPORT,
    at_least: int = 0,
) -> list[Client]:
    """Open ``clients`` browser contexts on the running ``app``, run them for ``seconds``, close them. After each
    step a client takes a number of audit actions drawn from ``actions``; ``pace``: see :class:`Client`;
    ``at_least``: see :func:`_client_loop`."""
    from playwright.async_api import async_playwright

    frames = [f for f in app.sources.frames if last_frame is None or f <= last_frame]
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=CHROMIUM, headless=True, args=HEADLESS_ARGS)
        try:
            contexts = [
                await browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
                for _ in range(clients)
            ]
            # One at a time: each new session on the server is matched to the page that opened it.
            cs = [await _connect(app, ctx, f"client{k}", random.Random(seed + k)) for k, ctx in enumerate(contexts)]
            for c in cs:
                c.pace = pace
            deadline = time.perf_counter() + seconds
            name = app.sources.seq.name
            await asyncio.gather(*(_client_loop(c, frames, name, deadline, actions, at_least) for c in cs))
            for ctx in contexts:
                await ctx.close()
        finally:
            await browser.close()
    return cs


# ------------------------------------------------------------------------------------------------ verification
def verify(db: Path, cs: list[Client]) -> dict:
    """Match every issued action to a row of the database file (read-only, after the server has closed it): by the
    id the app confirmed, else by content. Returns counts and the mismatches."""
    from sct_viz.audit import AuditStore

    with AuditStore(db, read_only=True) as store:
        rows = store.actions(include_undone=True)
    by_id = {r["id"]: r for r in rows}
    keys = ("seq", "frame", "box", "action", "note", "client", "undone")
    issued = [a for c in cs for a in c.issued]
    unmatched, wrong, used = [], [], set()
    for a in issued:
        if a["id"] is not None:
            r = by_id.get(a["id"])
            if r is None:
                unmatched.append(a)
            elif any(r[k] != a[k] for k in keys):
                wrong.append({"issued": a, "row": {k: r[k] for k in keys}})
            used.add(a["id"])
    for a in issued:
        if a["id"] is None:  # no confirmation came: look for the row by content
            hit = next((r for r in rows if r["id"] not in used and all(r[k] == a[k] for k in keys)), None)
            if hit is None:
                unmatched.append(a)
            else:
                used.add(hit["id"])
    extra = [r for r in rows if r["id"] not in used]
    return {
        "rows_found": len(rows),
        "rows_matched": len(used) - len(wrong),
        "missing": unmatched[:10],
        "wrong": wrong[:10],
        "unexpected_rows": [{k: r[k] for k in ("id", *keys)} for r in extra[:10]],
        "n_missing": len(unmatched),
        "n_wrong": len(wrong),
        "n_unexpected": len(extra),
    }


def _stats_ms(seconds: list[float]) -> dict:
    if not seconds:
        return {"n": 0, "median": None, "p95": None, "max": None}
    a = 1e3 * np.asarray(seconds)
    return {
        "n": len(a),
        "median": round(float(np.median(a)), 1),
        "p95": round(float(np.percentile(a, 95)), 1),
        "max": round(float(a.max()), 1),
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_load(
    seq: kitti.TrackingSequence,
    db: Path,
    clients: int = 4,
    seconds: float = 60.0,
    sources: Sources | None = None,
    last_frame: int | None = None,
    seed: int = 0,
    actions: tuple[int, ...] = ACTIONS_PER_STEP,
    pace: str = "page",
    at_least: int = 0,
) -> dict:
    """Start the app on ``seq`` with the audit database ``db``, drive it with ``clients`` browsers for ``seconds``,
    stop it and check the database. Returns the summary (``ok`` is False when anything was lost or errored)."""
    t0 = time.perf_counter()
    with capture_errors() as server_errors:
        app = App(seq, port=_free_port(), sources=sources, audit_db=db)
        stop = threading.Event()
        thread = threading.Thread(target=app.run, args=(stop,), name="sct-update-loop", daemon=True)
        thread.start()
        try:
            cs = asyncio.run(drive(app, clients, seconds, last_frame, seed, actions, pace, at_least=at_least))
            switch = [s for c in cs for s in c.session.switch_s]
        finally:
            stop.set()
            thread.join(timeout=10)
            app.stop()
    elapsed = time.perf_counter() - t0
    check = verify(db, cs)
    issued = [a for c in cs for a in c.issued]
    client_errors = [e for c in cs for e in c.errors]
    browser_errors = [e for c in cs for e in c.browser_errors]
    summary = {
        "bench": "viewer_load",
        "clients": clients,
        "seconds": seconds,
        "elapsed_s": round(elapsed, 1),
        "seq": seq.name,
        "frames_visited": [app.sources.frames[0], last_frame if last_frame is not None else app.sources.frames[-1]],
        "steps": sum(c.steps for c in cs),
        "steps_per_client": [c.steps for c in cs],
        "actions_issued": len(issued),
        "actions_per_client": [len(c.issued) for c in cs],
        "actions_by_kind": dict(collections.Counter(a["action"] for a in issued)),
        "undos_issued": sum(c.undos for c in cs),
        **{k: check[k] for k in ("rows_found", "rows_matched")},
        "switch_ms": _stats_ms(switch),
        "pace": pace,
        "step_roundtrip_ms": _stats_ms([s for c in cs for s in c.roundtrip_s]),
        "errors": {
            "server": server_errors[:10],
            "browser": browser_errors[:10],
            "clients": client_errors[:10],
            "missing_rows": check["missing"],
            "wrong_rows": check["wrong"],
            "unexpected_rows": check["unexpected_rows"],
        },
        "n_errors": {
            "server": len(server_errors),
            "browser": len(browser_errors),
            "clients": len(client_errors),
            "missing_rows": check["n_missing"],
            "wrong_rows": check["n_wrong"],
            "unexpected_rows": check["n_unexpected"],
        },
    }
    summary["ok"] = bool(issued) and not any(summary["n_errors"].values())
    return summary


# --------------------------------------------------------------------------------------------------------- main
def _prepared_sources(root: Path, seq_name: str, work: Path, last_frame: int) -> Sources:
    """Sources with every layer, as bench_viewer.py: predictions and pseudo-GT traces (untrained tiny model) for
    frames 0..last_frame, written into ``work`` unless already there."""
    import torch

    from sct_core.checkpoint import save_model
    from sct_core.data import cache_dir
    from sct_core.model import ModelConfig, SCTNet
    from sct_core.predict import DecodeConfig, run_predict
    from sct_core.prepare import PreparedSequence
    from sct_core.pseudo_gt_job import run_pseudo_gt

    seq = kitti.KittiTracking(root).sequence(seq_name)
    work.mkdir(parents=True, exist_ok=True)
    if not (work / f"{seq_name}.txt").is_file():
        torch.manual_seed(0)
        model = SCTNet(ModelConfig.tiny())
        save_model(work / "model.pt", model, model.cfg)
        run_predict(work / "model.pt", root, seq_name, work, DecodeConfig(score_threshold=0.0), progress=False)
    traces = work / "pgt" / "traces"
    wanted = range(0, min(last_frame, seq.num_frames - 4) + 1)
    if not all((traces / seq_name / f"{f:06d}.npz").is_file() for f in wanted):
        run_pseudo_gt(
            root, seq_name, work / "pgt", cache_dir(root) / "training" / seq_name, (0, wanted[-1] + 1), progress=False
        )
    prepared = PreparedSequence(seq, cache_dir(root) / "training" / seq_name)
    return Sources(seq, prepared, work, None, traces)


def main() -> int:
    from _common import emit, emit_machine

    from sct_core.data import ensure_sequences, resolve_root

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=None, help="KITTI tracking root (default: the embedded data)")
    parser.add_argument("--seq", default="0010")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--frames", type=int, default=12, help="clients step through frames 0..FRAMES")
    parser.add_argument("--work", type=Path, default=None, help="folder for predictions and traces (reused)")
    parser.add_argument("--synth-frames", type=int, default=0, help="generate a fresh N-frame sequence instead")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--pace",
        choices=("page", "server"),
        default="page",
        help="step again once the page shows the frame (as a person), or once the server pushed it (harder)",
    )
    args = parser.parse_args()
    emit_machine()
    tmp = Path(tempfile.mkdtemp(prefix="sct-load-"))
    if args.synth_frames:
        from sct_core.synth.generate import SynthConfig, generate

        root = tmp / "kitti"
        generate(root, [args.seq], SynthConfig(seed=0, frames=args.synth_frames, workers=2), progress=False)
    else:
        root = ensure_sequences(resolve_root(args.root), [args.seq]).path
    seq = kitti.KittiTracking(root).sequence(args.seq)
    last = min(args.frames, seq.num_frames - 1)
    sources = _prepared_sources(root, args.seq, args.work or tmp / "work", last)
    summary = run_load(seq, tmp / "audit.db", args.clients, args.seconds, sources, last, args.seed, pace=args.pace)
    emit(summary)
    sw, rt = summary["switch_ms"], summary["step_roundtrip_ms"]
    print(
        f"viewer under load ({args.clients} clients, {args.seconds:.0f} s): {summary['steps']} frame steps, "
        f"{summary['actions_issued']} audit actions, {summary['rows_found']} rows found; server-side switch "
        f"{sw['median']} ms median, p95 {sw['p95']}, max {sw['max']}; step seen ({args.pace}) {rt['median']} ms "
        f"median, p95 {rt['p95']}; errors {summary['n_errors']}; {'OK' if summary['ok'] else 'FAILED'}"
    )
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
