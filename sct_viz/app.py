"""The browser app (viser): step through a sequence and see why the method made each pseudo-GT box or failed to,
compare predictions with KITTI GT, and record what is wrong.

Each browser tab is a :class:`Session` with its own GUI, scene, frame and selection; all sessions share one
:class:`~sct_viz.sources.Sources` (data loaded on demand) and one audit store. GUI callbacks only record the
requested state; the server's update loop builds the tab's :class:`~sct_viz.scene.FrameScene` and pushes it inside
``client.atomic()``, so a frame switch never blocks the GUI.
"""

from __future__ import annotations

import errno
import json
import logging
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sct_core import kitti
from sct_viz.audit import AuditWriteError
from sct_viz.scene import FLAG_COLOUR, STATIC_CROP_COLOUR, FrameScene, frame_scene
from sct_viz.sources import Sources

log = logging.getLogger(__name__)

#: Frame switches timed per tab (:attr:`Session.switch_s`); bounded so a tab left open for days stays small.
SWITCH_HISTORY = 10_000

AUDIT_BUTTONS = {
    "gt": [
        ("Wrong box", "flag_wrong_box"),
        ("Wrong class", "flag_wrong_class"),
        ("Should be DontCare", "flag_should_be_dontcare"),
    ],
    "pred": [("Missing GT here", "mark_missing_gt")],
    "pgt": [
        ("Accept pseudo-GT", "accept_pgt"),
        ("Reject pseudo-GT", "reject_pgt"),
        ("Missing GT here", "mark_missing_gt"),
    ],
}


class PortInUseError(OSError):
    """The requested host:port cannot be resolved or bound; the message names --host or --port."""


def host_addresses(host: str, port: int = 0) -> list[tuple[socket.AddressFamily, tuple]]:
    """The (family, socket address) pairs ``host`` binds to, as the server resolves it (IPv4 and IPv6 alike).

    Raises:
        ValueError: ``port`` is outside 0..65535.
        PortInUseError: ``host`` is neither an address nor a name this machine resolves.
    """
    check_port_number(port)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        why = exc.strerror if isinstance(exc, socket.gaierror) else str(exc)
        raise PortInUseError(
            f"--host {host} cannot be resolved ({why}): give an address of this machine such as 127.0.0.1 or ::1"
        ) from None
    # getaddrinfo lists an address once per protocol; the server binds each address once.
    return list(dict.fromkeys((family, addr[:2]) for family, _, _, _, addr in infos))


def check_port_number(port: int) -> None:
    """ValueError naming --port unless ``port`` is a TCP port number (0: any free port, chosen at start-up)."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(
            f"--port must be a TCP port 0..65535 (0: any free port; the printed URL names it), got {port!r}"
        )


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` resolves to is a loopback address (only this machine can connect)."""
    import ipaddress

    return all(ipaddress.ip_address(addr[0].split("%")[0]).is_loopback for _, addr in host_addresses(host))


def check_port(host: str, port: int) -> None:
    """Fail early, with the option to change in the message, when ``host:port`` cannot be listened on."""
    for family, addr in host_addresses(host, port):
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:  # as the server binds it: "::" is IPv6 alone, not both families
                s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                s.bind(addr)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    hint = "the port is in use; pick another --port"
                elif exc.errno == errno.EACCES:
                    hint = "a port below 1024 needs privileges; pick another --port"
                elif exc.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT):
                    hint = f"--host {host} is not an address of this machine; bind 127.0.0.1, ::1 or 0.0.0.0"
                else:
                    hint = "check --host and --port"
                raise PortInUseError(f"cannot listen on {_host_port(addr[0], port)} ({exc.strerror}): {hint}") from None


def _host_port(host: str, port: int) -> str:
    """``host:port`` with an IPv6 address in brackets, as in a URL."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


@dataclass
class PendingAudit:
    """An audit write a tab asked for that the database does not hold yet: ``kind`` "record" (``args``: the
    keywords of :meth:`~sct_viz.audit.AuditStore.record`) or "undo" (those of ``undo_last``)."""

    kind: str
    args: dict

    def describe(self) -> str:
        return f"{self.args['action']} on `{self.args['box']}`" if self.kind == "record" else "undo"


@dataclass
class ViewState:
    """What one tab asked for; written by its callbacks, read by the update loop."""

    frame: int = 0
    playing: bool = False
    fps: float = 5.0
    show: dict = field(
        default_factory=lambda: {
            "points": True,
            "grid": True,
            "gt": True,
            "pred": True,
            "pgt": True,
            "markers": True,
            "inputs": False,
        }
    )
    colour_by: str = "height"
    iou_threshold: float = 0.5
    iou_mode: str = "bev"
    score_min: float = 0.1
    selected_row: int | None = None
    anchors: list = field(default_factory=lambda: [True, True, True])
    selected_box: str | None = None
    dirty: bool = True


def no_labels_text(label_path: Path) -> str:
    """The GT panel of a sequence without labels (markdown): why there is no comparison, and what the colours
    mean instead."""
    return (
        f"**This sequence has no labels** (`{label_path}` is missing): there is nothing to compare with, so no IoU "
        "comparison and no mAP. No box is a true or a false positive: predictions are drawn in their class colour, "
        "brighter for a higher score, pseudo-GT in a paler one. Audit actions still record (*Missing GT here* on a "
        "box starts a label)."
    )


def count_lines(c: dict, frame: int, st: ViewState) -> list[str]:
    """The per-frame counts of the GT panel (markdown lines); without labels, no TP, FP or missed count."""
    if c.get("labelled", True):
        lines = [f"frame **{frame}** · {c['points']:,} points · GT {c['gt']} ({c['gt_evaluated']} evaluated)"]
    else:
        lines = [f"frame **{frame}** · {c['points']:,} points · no labels"]
    if "pred" in c:
        if c.get("pred_tp") is None:
            lines.append(f"predictions {c['pred']} (score ≥ {st.score_min:.2f}; not compared: no labels)")
        else:
            lines.append(
                f"predictions {c['pred']}: TP {c['pred_tp']}, FP {c['pred'] - c['pred_tp']}, "
                f"missed GT {c['missed']} @ {st.iou_mode.upper()} IoU {st.iou_threshold:.2f}"
            )
    if "pgt" in c:
        compared = f": TP {c['pgt_tp']}, FP {c['pgt'] - c['pgt_tp']}" if c.get("pgt_tp") is not None else ""
        lines.append(
            f"pseudo-GT {c['pgt']}{compared}; sampled {c['sampled']}, U+ {c['positive']}, ignored {c['ignored']}, "
            f"static held {c.get('held', 0)}"
        )
    return lines


class Session:
    """One browser tab: its GUI handles, its state and what it currently shows."""

    def __init__(self, app: App, client: object) -> None:
        self.app = app
        self.client = client
        self.state = ViewState(frame=app.sources.frames[0])
        self.lock = threading.Lock()
        self.shown: FrameScene | None = None
        self.last_update_s: float | None = None
        # Seconds from a frame request reaching the server (the GUI callback) to that frame's scene being pushed,
        # waiting in the update loop behind other tabs included: what a person feels, unlike last_update_s alone.
        # One float per switch (benchmarks/bench_viewer_load.py reads it).
        self.switch_s: deque[float] = deque(maxlen=SWITCH_HISTORY)
        self._requested_at: float | None = None
        # Audit actions (and undos) this tab took that are not in the database yet, oldest first: a write that
        # failed keeps its action here, shown in the tab, until a retry (the Retry button, or the next action,
        # which saves these first) writes it. One lock orders the tab's saves, which viser's thread pool may run
        # at the same time.
        self.pending: list[PendingAudit] = []
        self._audit_lock = threading.Lock()
        self._audit_note: object | None = None
        self._build_gui()

    # ------------------------------------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.client.gui  # type: ignore[attr-defined]
        src = self.app.sources
        frames = src.frames
        labelled = src.seq.has_labels
        gui.add_markdown(
            f"**sct** · sequence `{src.seq.name}` · {len(frames)} frames · model: {src.model_origin}"
            + ("" if labelled else " · **no labels**")
        )
        with gui.add_folder("Frames"):
            self.slider = gui.add_slider("Frame", min=frames[0], max=frames[-1], step=1, initial_value=frames[0])
            nav = gui.add_button_group("Step", ["◀ Prev", "Next ▶"])
            self.play = gui.add_checkbox("Play", False)
            fps = gui.add_slider("Speed (frames/s)", min=1, max=10, step=1, initial_value=5)
            # Without labels nothing is a miss or a false alarm: those two are disabled, the flag search is not.
            self.jump_gt = gui.add_button_group(
                "Next frame with",
                ["miss", "false alarm"],
                disabled=not labelled,
                hint=None if labelled else "no labels: nothing is a miss or a false alarm",
            )
            jump_flag = gui.add_button("Next flagged frame")
        with gui.add_folder("Layers"):
            toggles = {
                k: gui.add_checkbox(label, True, disabled=k == "gt" and not labelled)
                for k, label in (
                    ("points", "LiDAR points"),
                    ("grid", "BEV grid bounds"),
                    ("gt", "KITTI GT" if labelled else "KITTI GT (no labels)"),
                    ("pred", "Predictions"),
                    ("pgt", "Pseudo-GT"),
                    ("markers", "Sampled pixels"),
                )
            }
            colour = gui.add_dropdown("Colour points by", ["height", "intensity", "tracked"], initial_value="height")
            score = gui.add_slider("Prediction score ≥", min=0.0, max=1.0, step=0.01, initial_value=0.1)
        iou = mode = None
        with gui.add_folder("GT comparison"):
            if labelled:
                iou = gui.add_slider("IoU threshold", min=0.1, max=0.9, step=0.05, initial_value=0.5)
                mode = gui.add_dropdown("IoU in", ["bev", "2d"], initial_value="bev")
            else:
                # An IoU threshold with nothing to compare with would only suggest a comparison that is not made.
                self.no_labels_md = gui.add_markdown(no_labels_text(src.seq.label_path))
            self.counts_md = gui.add_markdown("")
            if labelled:
                with gui.add_folder("Sequence mAP (predictions)", expand_by_default=False):
                    gui.add_markdown(src.metrics_table())
        with gui.add_folder("Sampled pixel"):
            self.pixel_dd = gui.add_dropdown("Pixel (by kappa)", ["-"], initial_value="-")
            anchor_boxes = [gui.add_checkbox(f"Anchor: {n}", True) for n in src.pgt_cfg.anchor_names]
            self.pixel_md = gui.add_markdown("_select a sampled pixel (list, or click its marker)_")
        with gui.add_folder("Box and audit"):
            self.box_dd = gui.add_dropdown("Box", ["-"], initial_value="-")
            self.box_md = gui.add_markdown("_click a box in the 3D view or pick one above_")
            self.audit_buttons = {
                layer: [(gui.add_button(label, visible=False), action) for label, action in items]
                for layer, items in AUDIT_BUTTONS.items()
            }
            self.note = gui.add_text("Note", "")
            save_note = gui.add_button("Save note")
            undo = gui.add_button("Undo my last action")
            self.retry = gui.add_button("Retry saving", visible=False, color="red")
            self.audit_md = gui.add_markdown("" if self.app.audit else "_no audit database (--audit-db)_")
        with gui.add_folder("Images"):
            self.image = gui.add_image(np.zeros((375, 1242, 3), np.uint8), label="Camera (image_02)", format="jpeg")
            self.bev_img = gui.add_image(
                np.zeros((608, 608, 3), np.uint8), label="BEV input (height, intensity, density)", format="jpeg"
            )
            self.conf_img = gui.add_image(np.zeros((304, 304, 3), np.uint8), label="Predicted confidence", format="png")
            # Off by default: these run the network on every frame switch.
            toggles["inputs"] = gui.add_checkbox("Show BEV input and confidence map", False)
        self.status = gui.add_markdown("")

        def set_(**kw: object) -> None:
            with self.lock:
                for k, v in kw.items():
                    setattr(self.state, k, v)
                self.state.dirty = True

        # What a browser sends is only checked for its type by viser: a dropdown's value can be any string and a
        # slider's any number (NaN included). Only the options this server offered, and numbers within the
        # slider's range, go further.
        def on_choice(handle: object, apply: object) -> None:
            def cb(_e: object) -> None:
                value = str(handle.value)  # type: ignore[attr-defined]
                if value in handle.options:  # type: ignore[attr-defined]
                    apply(value)  # type: ignore[operator]

            handle.on_update(cb)  # type: ignore[attr-defined]

        def bounded(handle: object) -> float:
            value, lo, hi = float(handle.value), float(handle.min), float(handle.max)  # type: ignore[attr-defined]
            return lo if not np.isfinite(value) else min(max(value, lo), hi)

        self.slider.on_update(lambda _e: self.request(int(self.slider.value)))
        nav.on_click(
            lambda e: self.request(self.state.frame + (1 if "Next" in e.target.value else -1), move_slider=True)
        )
        self.play.on_update(lambda _e: set_(playing=bool(self.play.value)))
        fps.on_update(lambda _e: set_(fps=bounded(fps)))
        self.jump_gt.on_click(lambda e: self.jump(str(e.target.value)))
        jump_flag.on_click(lambda _e: self.jump("flag"))
        for key, box in toggles.items():
            box.on_update(lambda _e, k=key, b=box: (self.state.show.__setitem__(k, bool(b.value)), set_()))
        on_choice(colour, lambda v: set_(colour_by=v))
        score.on_update(lambda _e: set_(score_min=bounded(score)))
        if iou is not None and mode is not None:
            iou.on_update(lambda _e: set_(iou_threshold=bounded(iou)))
            on_choice(mode, lambda v: set_(iou_mode=v))
        on_choice(self.pixel_dd, self.select_pixel_option)
        for i, box in enumerate(anchor_boxes):
            box.on_update(lambda _e, i=i, b=box: (self.state.anchors.__setitem__(i, bool(b.value)), set_()))
        on_choice(self.box_dd, self.select_box)
        for buttons in self.audit_buttons.values():
            for button, action in buttons:
                button.on_click(lambda _e, a=action: self.audit(a))
        save_note.on_click(lambda _e: self.audit("note", str(self.note.value)))
        self.client.scene.on_click()(  # type: ignore[attr-defined]
            lambda e: self.on_click(np.asarray(e.ray_origin, float), np.asarray(e.ray_direction, float))
        )
        undo.on_click(lambda _e: self.undo())
        self.retry.on_click(lambda _e: self.save_pending())

    # --------------------------------------------------------------------------------------------- requests
    def request(self, frame: int, move_slider: bool = False) -> None:
        frames = self.app.sources.frames
        frame = int(min(max(frame, frames[0]), frames[-1]))
        with self.lock:
            changed = frame != self.state.frame
            if changed:
                self.state.frame, self.state.dirty = frame, True
                self.state.selected_row, self.state.selected_box = None, None
                if self._requested_at is None:  # the oldest request not yet drawn is the one that waited longest
                    self._requested_at = time.perf_counter()
        if changed:
            # The selection is per frame (box ids are rows of one frame), so the dropdowns drop it too. Left showing
            # the old entry, picking that same entry in the new frame sends nothing (the browser only reports a
            # change) and the box could not be selected; and an entry missing from the new frame's options is reset
            # by viser later, in the update loop, whose callback would cost a second redraw of the frame.
            self.box_dd.value = "-"
            self.pixel_dd.value = "-"
        if move_slider and int(self.slider.value) != frame:
            self.slider.value = frame

    def jump(self, what: str) -> None:
        if what not in ("miss", "false alarm", "flag"):  # the label of a button of the group, sent by the browser
            return
        src = self.app.sources
        if what != "flag" and not src.seq.has_labels:  # the buttons are disabled; a browser may send it anyway
            self.status.content = f"no labels ({src.seq.label_path} is missing): no frame has a {what}"
            return
        later = [f for f in src.frames if f > self.state.frame]
        if what == "flag":
            flagged = {a["frame"] for a in self.app.audit.actions(seq=src.seq.name)} if self.app.audit else set()
            hits = [f for f in later if f in flagged]
        else:
            summary = src.frame_summaries(self.state.iou_threshold, self.state.iou_mode)
            key = "missed" if what == "miss" else "false_alarms"
            hits = [f for f in later if summary.get(f, {}).get(key, 0) > 0]
        if hits:
            self.request(hits[0], move_slider=True)
        else:
            self.status.content = f"no later frame with a {what}"

    def select_pixel_option(self, option: str) -> None:
        row = None if option == "-" else int(option.split("#")[1].split()[0])
        with self.lock:
            self.state.selected_row, self.state.dirty = row, True

    def select_box(self, box_id: str) -> None:
        with self.lock:
            self.state.selected_box = None if box_id == "-" else box_id.split(" ")[0]
            self.state.dirty = True

    def audit(self, action: str, note: str = "") -> None:
        store = self.app.audit
        if store is None:
            self.audit_md.content = "_no audit database: start the app with --audit-db F_"
            return
        # Frame and box read together: a frame step's callback can run at the same time (viser's thread pool), and
        # reading them apart could record the old frame's box id on the new frame.
        with self.lock:
            frame, box = self.state.frame, self.state.selected_box or "frame"
        if action != "note" and box == "frame":
            self.audit_md.content = "_select a box first_"
            return
        fields = self._box_fields(box)
        record = {
            "seq": self.app.sources.seq.name,
            "frame": frame,
            "box": box,
            "action": action,
            "note": note,
            "client": f"tab-{self.client.client_id}",  # type: ignore[attr-defined]
            "box_fields": fields,
            "time_s": time.time(),  # the time of the click, kept when a failed write is retried
        }
        with self._audit_lock:
            self.pending.append(PendingAudit("record", record))
        self.save_pending()

    def undo(self) -> None:
        if self.app.audit is None:
            return
        with self._audit_lock:
            if self.pending and self.pending[-1].kind == "record":
                # This tab's last action never reached the database: taking it back is dropping it.
                dropped = self.pending.pop()
                self.audit_md.content = f"undone (it was not saved): {dropped.describe()}" + self._pending_text()
                self.retry.visible = bool(self.pending)
                return
            self.pending.append(PendingAudit("undo", {"client": f"tab-{self.client.client_id}"}))  # type: ignore[attr-defined]
        self.save_pending()

    def save_pending(self) -> None:
        """Write this tab's pending audit actions in order, each in its own transaction.

        The first write that fails (:class:`~sct_viz.audit.AuditWriteError`: read-only file, full disk, lock
        timeout) stops the pass: it and the later actions stay pending, the tab says so (the audit text, a
        notification and the Retry button) and the server logs it. An action the store refuses for its fields
        (ValueError) could never be written: it is dropped with the reason shown.
        """
        store = self.app.audit
        if store is None:
            return
        lines: list[str] = []
        with self._audit_lock:
            while self.pending:
                item = self.pending[0]
                try:
                    if item.kind == "record":
                        row = store.record(**item.args)
                        lines.append(f"saved #{row}: {item.args['action']} on `{item.args['box']}`")
                    else:
                        done = store.undo_last(**item.args)
                        lines.append(f"undone #{done['id']}: {done['action']}" if done else "_nothing to undo_")
                except AuditWriteError as exc:
                    log.warning(
                        "tab %s: audit write failed, %d kept pending: %s",
                        item.args.get("client"),
                        len(self.pending),
                        exc,
                    )
                    self._show_failure(str(exc), lines)
                    return
                except ValueError as exc:  # e.g. a note over the length limit: tell the auditor, not fail silently
                    lines.append(f"_not saved: {exc}_")
                self.pending.pop(0)
            self.retry.visible = False
            if self._audit_note is not None:  # the failure it announced is over
                self._audit_note.remove()  # type: ignore[attr-defined]
                self._audit_note = None
            self.audit_md.content = "  \n".join(lines)
        with self.lock:
            self.state.dirty = True

    def _show_failure(self, why: str, saved: list[str]) -> None:
        n = len(self.pending)
        text = (
            f"**not saved:** {why}. {n} action{'s' if n != 1 else ''} of this tab kept pending: "
            "press *Retry saving* (or act again) once the database can be written; closing the tab loses "
            "them (the server's log lists them)."
        )
        self.audit_md.content = "  \n".join([*saved, text])
        self.retry.visible = True
        if self._audit_note is not None:
            self._audit_note.remove()  # type: ignore[attr-defined]
        self._audit_note = self.client.add_notification(  # type: ignore[attr-defined]
            "Audit action not saved", text.replace("**", "").replace("*", ""), color="red", with_close_button=True
        )

    def _pending_text(self) -> str:
        n = len(self.pending)
        return f"  \n{n} action{'s' if n != 1 else ''} still pending: press *Retry saving*" if n else ""

    def unsaved(self) -> list[dict]:
        """The pending actions as JSON-able dicts (for the server's log when the tab closes with some)."""
        with self._audit_lock:
            return [{"kind": p.kind, **p.args} for p in self.pending]

    def _box_fields(self, box_id: str) -> dict | None:
        fs = self.shown
        if fs is None:
            return None
        for layer in (fs.gt, fs.pred, fs.pgt, fs.missed):
            if box_id in layer.ids:
                return layer.fields[layer.ids.index(box_id)]
        return None

    # ---------------------------------------------------------------------------------------------- drawing
    def update(self) -> float | None:
        """Apply the requested state if it changed; returns the seconds it took (None: nothing to do)."""
        with self.lock:
            if not self.state.dirty:
                return None
            self.state.dirty = False
            requested, self._requested_at = self._requested_at, None
            st = ViewState(
                **{
                    k: (dict(v) if isinstance(v, dict) else list(v) if isinstance(v, list) else v)
                    for k, v in self.state.__dict__.items()
                }
            )
        t0 = time.perf_counter()
        src = self.app.sources
        trace = src.trace(st.frame)
        fs = frame_scene(
            src.seq,
            st.frame,
            src.frame_predictions(st.frame),
            trace,
            st.iou_threshold,
            st.iou_mode,
            st.score_min,
            st.colour_by,
            st.selected_row,
            src.bev_cfg,
        )  # type: ignore[arg-type]
        fs.notes = src.notes + fs.notes
        flags = self.app.audit.flags_for(src.seq.name, st.frame) if self.app.audit else {}
        self._draw(fs, st, trace, flags)
        self.shown = fs
        done = time.perf_counter()
        self.last_update_s = done - t0
        if requested is not None:
            self.switch_s.append(done - requested)
        src.prefetch(st.frame + 1)  # stepping and playing go forward
        return self.last_update_s

    def _draw(self, fs: FrameScene, st: ViewState, trace: dict | None, flags: dict) -> None:
        scene = self.client.scene  # type: ignore[attr-defined]
        src = self.app.sources
        with self.client.atomic():  # type: ignore[attr-defined]
            scene.add_point_cloud(
                "/points",
                fs.points_velo,
                fs.point_colours,
                point_size=0.03,
                precision="float32",
                visible=st.show["points"],
            )
            scene.add_line_segments(
                "/grid", fs.grid, (120, 120, 120), thickness=1.5, thickness_units="screen", visible=st.show["grid"]
            )
            for name, layer in (("gt", fs.gt), ("pred", fs.pred), ("pgt", fs.pgt), ("missed", fs.missed)):
                seg, col = layer.segments()
                for k, box_id in enumerate(layer.ids):
                    if box_id in flags:
                        col[k * 14 : (k + 1) * 14] = FLAG_COLOUR
                vis = st.show.get(name if name != "missed" else "gt", True) and len(seg) > 0
                scene.add_line_segments(
                    f"/{name}",
                    seg if len(seg) else np.zeros((1, 2, 3)),
                    col if len(col) else np.zeros((1, 2, 3), np.uint8),
                    thickness=3.0 if name == "missed" else 2.0,
                    thickness_units="screen",
                    visible=vis,
                )
            self._markers(fs, st)
            self._detail(fs, st)
            if fs.image is not None:
                self.image.image = fs.image
            self.image.visible = fs.image is not None
            self.bev_img.visible = self.conf_img.visible = st.show["inputs"]
            if st.show["inputs"]:
                bev, conf = src.input_images(st.frame)
                self.bev_img.image, self.conf_img.image = bev, conf
            self.counts_md.content = "  \n".join(count_lines(fs.counts, fs.frame, st))
            extra = []
            if trace is None:
                extra.append("_no trace for this frame (no K frames after it)_")
            if flags:
                extra.append(f"flags: {sum(len(v) for v in flags.values())} on {len(flags)} boxes")
            if extra:
                self.counts_md.content += "  \n" + "  \n".join(extra)
            self.status.content = "  \n".join(fs.notes)
            options = ["-"] + [
                f"{i} {fs_id}"
                for layer in (fs.gt, fs.pred, fs.pgt)
                for i, fs_id in [(lid, layer.texts[k]) for k, lid in enumerate(layer.ids)]
            ]
            if list(self.box_dd.options) != options:
                self.box_dd.options = options
            if trace is not None:
                kmax = np.where(np.isfinite(trace["kappa"]), trace["kappa"], -np.inf).max(axis=1)
                order = np.argsort(-kmax)
                opts = ["-"] + [f"#{r} κ {kmax[r]:.2f}{' U+' if trace['positive'][r] else ''}" for r in order]
                if list(self.pixel_dd.options) != opts:
                    self.pixel_dd.options = opts
            self._box_info(fs, st, flags)

    def on_click(self, origin: np.ndarray, direction: np.ndarray) -> None:
        """A click in the 3D view: select the sampled pixel or box nearest to the clicked ray.

        One pointer handler instead of one clickable mesh per object keeps a frame switch to a few scene messages.
        """
        fs = self.shown
        if fs is None:
            return
        d = direction / max(float(np.linalg.norm(direction)), 1e-9)

        def ray_distance(p: np.ndarray) -> np.ndarray:
            v = p - origin
            t = np.clip(v @ d, 0.0, None)
            return np.linalg.norm(v - t[:, None] * d, axis=1)

        best: tuple[float, str, object] | None = None
        if self.state.show["markers"] and len(fs.markers):
            dist = ray_distance(fs.markers.astype(np.float64))
            i = int(np.argmin(dist))
            if dist[i] < 0.5:
                best = (float(dist[i]), "pixel", int(fs.marker_rows[i]))
        for name, layer in (("gt", fs.gt), ("pred", fs.pred), ("pgt", fs.pgt)):
            if not self.state.show[name] or len(layer) == 0:
                continue
            centres = layer.corners.mean(axis=1)
            size = np.linalg.norm(layer.corners[:, 0] - layer.corners[:, 6], axis=1) / 2
            dist = ray_distance(centres) / np.maximum(size, 0.3)
            i = int(np.argmin(dist))
            if dist[i] < 1.0 and (best is None or dist[i] * 0.5 < best[0]):
                best = (float(dist[i]) * 0.5, "box", layer.ids[i])
        if best is None:
            return
        if best[1] == "pixel":
            with self.lock:
                self.state.selected_row, self.state.dirty = best[2], True  # type: ignore[assignment]
        else:
            self.select_box(str(best[2]))

    def _markers(self, fs: FrameScene, st: ViewState) -> None:
        scene = self.client.scene  # type: ignore[attr-defined]
        colours = fs.marker_colours.copy()
        if st.selected_row is not None and 0 <= st.selected_row < len(colours):
            colours[st.selected_row] = (255, 255, 255)
        scene.add_point_cloud(
            "/markers",
            fs.markers if len(fs.markers) else np.zeros((1, 3), np.float32),
            colours if len(colours) else np.zeros((1, 3), np.uint8),
            point_size=0.35,
            point_shape="circle",
            precision="float32",
            visible=st.show["markers"] and len(colours) > 0,
        )

    def _detail(self, fs: FrameScene, st: ViewState) -> None:
        scene = self.client.scene  # type: ignore[attr-defined]
        for h in getattr(self, "_detail_handles", []):
            h.remove()
        self._detail_handles = []
        d = fs.detail
        if d is None:
            self.pixel_md.content = "_select a sampled pixel (list, or click its marker)_"
            return
        for an, on in enumerate(st.anchors):
            if not on or an >= len(d.cylinders):
                continue
            cyl = d.cylinders[an]
            self._detail_handles.append(
                scene.add_line_segments(
                    f"/detail/cyl{an}", cyl.rings(), cyl.colour, thickness=1.5, thickness_units="screen"
                )
            )
            seg, col = d.boxes[an].segments()
            self._detail_handles.append(
                scene.add_line_segments(f"/detail/fit{an}", seg, col, thickness=2.0, thickness_units="screen")
            )
            for k, pts in enumerate(d.tracked[an]):
                if len(pts):
                    colour = d.boxes[an].colours[k]
                    self._detail_handles.append(
                        scene.add_point_cloud(
                            f"/detail/q{an}_{k}",
                            pts.astype(np.float32),
                            tuple(int(v) for v in colour),
                            point_size=0.06,
                            precision="float32",
                        )
                    )
        if len(d.static_points):
            # Not under an anchor's toggle: the static box was fitted to one crop (the largest anchor the pixel's
            # crop looked like), whichever anchors are shown. Larger than the tracked points, so that it rings the
            # k = 0 points it shares with them and shows the points that kept no track on their own.
            self._detail_handles.append(
                scene.add_point_cloud(
                    "/detail/static_crop",
                    d.static_points.astype(np.float32),
                    STATIC_CROP_COLOUR,
                    point_size=0.09,
                    precision="float32",
                )
            )
        rows = ["| anchor | points | moving | inconsistency | κ | |", "|---|---|---|---|---|---|"]
        for t in d.table:
            rows.append(
                f"| {t['anchor']} | {t['n_points']} | {t['moving']:.2f} | {t['inconsistency']:.2f} | "
                f"{t['kappa']:.2f} | {'**chosen**' if t['chosen'] else ''} |"
            )
        self.pixel_md.content = (
            f"pixel {d.pixel} ({'high' if d.high else 'low'} set) · κ raw {d.kappa_raw:.3f}, "
            f"robust {d.kappa_robust:.3f} · **{d.status}**\n\n"
            + "\n".join(rows)
            + "\n\ntracked sets and fitted boxes coloured by k = 0..K"
            + (
                f"; static crop (violet): the {len(d.static_points)} points of frame t the static box is fitted to"
                if len(d.static_points)
                else ""
            )
        )

    def _box_info(self, fs: FrameScene, st: ViewState, flags: dict) -> None:
        box = st.selected_box
        fields = self._box_fields(box) if box else None
        layer = box.split(":")[0] if box else None
        for name, buttons in self.audit_buttons.items():
            for button, _ in buttons:
                button.visible = fields is not None and name == layer
        if fields is None:
            self.box_md.content = "_click a box in the 3D view or pick one above_"
            return
        text = "  \n".join(f"{k}: `{v}`" for k, v in fields.items())
        if box in flags:
            text += "  \n**flags:** " + ", ".join(flags[box])
        self.box_md.content = f"**{box}**  \n{text}"


class App:
    """A running viewer of one sequence, one :class:`Session` per browser tab."""

    def __init__(
        self,
        seq: kitti.TrackingSequence,
        host: str = "127.0.0.1",
        port: int = 8080,
        sources: Sources | None = None,
        audit_db: Path | None = None,
    ) -> None:
        import viser

        from sct_core.data import cache_dir
        from sct_core.prepare import PreparedSequence

        check_port(host, port)
        if not seq.frames("velodyne"):
            raise FileNotFoundError(f"sequence {seq.name} has no scans under {seq.split_dir / 'velodyne'}")
        root = seq.split_dir.parent
        self.sources = sources or Sources(seq, PreparedSequence(seq, cache_dir(root) / seq.split_dir.name / seq.name))
        self.audit = None
        if audit_db is not None:
            from sct_viz.audit import AuditStore

            self.audit = AuditStore(Path(audit_db))
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.initial_camera.position = (-18.0, 0.0, 14.0)
        self.server.initial_camera.look_at = (12.0, 0.0, 0.0)
        self.sessions: dict[int, Session] = {}
        self._lock = threading.Lock()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        return f"http://{_host_port(self.server.get_host(), self.server.get_port())}"

    def _connect(self, client: object) -> None:
        session = Session(self, client)
        with self._lock:
            self.sessions[client.client_id] = session  # type: ignore[attr-defined]

    def _disconnect(self, client: object) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)  # type: ignore[attr-defined]
        if session is not None:
            self._last_save(session)

    def _last_save(self, session: Session) -> None:
        """A closing tab's pending audit actions: one more try, and what still fails goes to the log, whole, so
        that it can be recorded by hand rather than vanish."""
        if not session.pending:
            return
        session.save_pending()
        for action in session.unsaved():
            log.error("audit action lost with its tab (the database could not be written): %s", json.dumps(action))

    def update(self) -> list[float]:
        """One pass of the update loop over every tab; returns the seconds each update took."""
        with self._lock:
            sessions = list(self.sessions.values())
        out = []
        now = time.perf_counter()
        for s in sessions:
            st = s.state
            if st.playing and now - getattr(s, "_last_step", 0.0) >= 1.0 / max(st.fps, 0.1):
                s._last_step = now
                frames = self.sources.frames
                s.request(st.frame + 1 if st.frame < frames[-1] else frames[0], move_slider=True)
            try:
                dt = s.update()
            except Exception as exc:  # one tab's bad frame must not stop the others
                # ...but it is logged: shown only in that tab, a failure would leave no trace on the server.
                log.exception("update of tab %s (frame %s) failed", getattr(s.client, "client_id", "?"), st.frame)
                s.status.content = f"**error:** {exc}"
                dt = None
            if dt is not None:
                out.append(dt)
        return out

    def run(self, stop: threading.Event | None = None) -> None:
        while stop is None or not stop.is_set():
            self.update()
            time.sleep(0.01)

    def stop(self) -> None:
        with self._lock:
            sessions = list(self.sessions.values())
        for session in sessions:
            self._last_save(session)
        self.server.stop()
        if self.audit is not None:
            self.audit.close()

    def serve_until_interrupted(self) -> None:
        """Run the update loop until Ctrl-C, then stop the server and close the audit store (the example apps)."""
        try:
            self.run()
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()
