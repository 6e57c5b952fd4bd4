"""The viewer: a Viser app to browse episodes, scrub their streams and correct stage labels.

One `Session` per connected browser tab: each has its own episode, step, edit draft and annotator, so two annotators
can work at once; the catalog (shared, behind one lock) refuses a save based on a revision that is no longer the
newest. Frames are rendered by one worker thread per session that always draws the latest requested step, so a fast
scrub never queues up stale frames; every stream of the step goes out as one composite picture (the browser's cost is
per image), and the charts' step marker follows, coalesced, once the picture is out.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from collector import Dataset, StaleRevision, UserError
from collector.format.analysis import read_analysis
from collector.format.assign import Progress, tally
from collector.format.catalog import STATUSES
from collector.format.stage_vocabulary import merged, readable_from, renamed, stage_map

from .guard import Guard, guarding
from .labels import Draft, boundaries_of, describe_changes, labels_of
from .media import EpisodeMedia, MediaConfig, declaration
from .timelines import (MODALITY_COLOURS, STAGE_COLOURS, action_chart, colour, legend_html, marker, score_chart,
                        stage_chart, vector_chart)
from .workbench import SORTS, Bridge, layout, sort_rows, state_html, table_html

ROW_SOURCES = ("human", "llm", "rule", "changepoint", "truth")   # stage-label rows, top to bottom
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")
PAGE_ROWS = 40          # episodes a page of the episode table
SHOW = ("all episodes", "my queue", "my queue: left", "flagged")   # then "flag: NAME" for each quality flag
LOOPBACK = ("127.0.0.1", "localhost", "::1")
NO_EPISODE = "(no episode)"
DRAG_MERGE_S = 1.0      # slider updates closer than this are one drag: one undo step
MARK_EVERY_S = 0.1      # the charts' "now" marker moves at most this often: each move redraws every chart
MARK_AFTER_S = 0.03     # ... and this long after a new picture went out, so the browser decodes the picture first


@dataclass
class ViewerConfig:
    host: str = "127.0.0.1"
    port: int = 8080
    annotator: str = field(default_factory=lambda: os.environ.get("USER", ""))
    annotators: tuple[str, ...] = ()   # beyond loopback: one token each (default: just `annotator`)
    media: MediaConfig = field(default_factory=MediaConfig)


class Viewer:
    def __init__(self, dataset: str | Path, config: ViewerConfig = ViewerConfig()):
        import viser
        self.config = config
        self.ds = Dataset(dataset)
        self.catalog_lock = threading.RLock()
        self.sessions: dict[int, Session] = {}
        self._table: list[dict] | None = None
        self.annotators: list[str] = []
        self.progress: dict[str, Progress] = {}   # annotator -> their queue's progress (with the table)
        from collector.format.quality import ensure_quality
        ensure_quality(self.ds)   # once per dataset: stored in the catalog
        loopback = config.host in LOOPBACK
        names = [a for a in (config.annotators or (config.annotator,)) if a]
        if not loopback and not names:
            raise UserError("--host beyond loopback needs the annotators' names (--annotators a,b or --annotator)")
        self.guard = Guard.for_annotators(loopback, names)
        with guarding(self.guard):
            self.server = viser.ViserServer(host=config.host, port=config.port, verbose=False)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        """The address to open (beyond loopback, each annotator has their own: `urls`)."""
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else os.uname().nodename
        return f"http://{host}:{self.port}"

    @property
    def urls(self) -> dict[str, str]:
        """Each annotator's URL with their token (beyond loopback); on loopback, {"": url}."""
        if self.guard.loopback:
            return {"": self.url}
        return {who: f"{self.url}/?token={token}" for token, who in self.guard.tokens.items()}

    def annotator_of(self, client) -> str | None:
        """The annotator whose token the client's connection carried (None on loopback)."""
        conn = self.server._websock_server._live_connections.get(client.client_id)
        return self.guard.annotator_of(conn.request.headers) if conn is not None and conn.request else None

    def _connect(self, client):
        self.sessions[client.client_id] = Session(self, client)

    def _disconnect(self, client):
        s = self.sessions.pop(client.client_id, None)
        if s:
            s.close()

    def catalog(self):
        return self.ds.catalog

    def table(self) -> list[dict]:
        """Every episode as a row of the episode table (recording order), with its annotators and quality issues;
        kept until a save or review changes it."""
        with self.catalog_lock:
            if self._table is None:
                from collector.format.quality import quality_table
                cat = self.catalog()
                episodes = cat.episodes()
                assigned, done = cat.assignments(), cat.human_authors()
                quality = quality_table(self.ds)
                self._table = [
                    {"id": e.id, "order": i, "task": e.task, "duration": e.duration_s, "status": e.status,
                     "annotators": assigned.get(e.id, []),
                     "done": sorted(done.get(e.id, ())),
                     "issues": quality[e.id].issues if e.id in quality else [],
                     "score": quality[e.id].score if e.id in quality else 0.0,
                     "raised": quality[e.id].raised if e.id in quality else []}
                    for i, e in enumerate(episodes)]
                self.annotators = sorted({a for r in self._table for a in r["annotators"] + r["done"]})
                self.progress = {q.annotator: q for q in tally(assigned, done)}
            return self._table

    def episode_changed(self, episode_id: str, by: "Session", message: str):
        """Tell the other sessions showing this episode that its labels or review changed."""
        with self.catalog_lock:
            self._table = None
        for s in list(self.sessions.values()):
            s.refresh_browser()
            if s is not by and s.episode_id == episode_id:
                s.labels_changed_elsewhere(message)

    def stages_changed(self, task: str, by: "Session", message: str):
        """Tell every session that a task's stage names changed (a rename or merge from one of them)."""
        for s in list(self.sessions.values()):
            s.stages_changed(task, message if s is not by else None)

    def stop(self):
        for s in list(self.sessions.values()):
            s.close()
        self.server.stop()
        self.ds.close()


class Session:
    def __init__(self, viewer: Viewer, client):
        self.viewer, self.client = viewer, client
        self.lock = threading.RLock()
        self.media: EpisodeMedia | None = None
        self.episode_id: str | None = None
        self.task: str | None = None
        self.vocab = None               # the task's current stage vocabulary (collector/format/stage_vocabulary.py)
        self.hidden: list = []          # revisions written under stages a proposal replaced: kept, not shown
        self.draft: Draft | None = None
        self.rows: list[tuple[str, list[int]]] = []
        self.step = 0
        self.playing = False
        self.alive = True
        self._want: int | None = None
        self._wake = threading.Condition()
        self._nudging = threading.Lock()   # Viser runs key commands in a thread pool: two quick J/L presses at once
        self._frame = None             # the one image showing every stream of the current step
        self._marked: int | None = None   # the step the charts' marker shows
        self._marked_at = self._unmarked_since = 0.0
        self._shown: int | None = None    # the step the picture shows
        self._charts: dict[str, object] = {}
        self._timeline_widgets: list = []
        self.sort, self.descending = "recorded", False
        self._bar = {"Save revision": self.save, "Undo": self.undo, "Accept": lambda: self.review("accepted"),
                     "Reject": lambda: self.review("rejected"), "Next to do": self.open_unreviewed}
        self.bridge = Bridge()
        self._build()
        threading.Thread(target=self._render_loop, daemon=True, name=f"render-{client.client_id}").start()
        threading.Thread(target=self._play_loop, daemon=True, name=f"play-{client.client_id}").start()
        self.refresh_browser()

    # ---------------------------------------------------------------- layout
    def _build(self):
        g = self.client.gui
        g.configure_theme(control_width="large", show_logo=False, show_share_button=False)
        g.main_panel.dock_left()
        g.main_panel.set_width(layout(1600, 1000).control)
        # the workbench script and its bridge (workbench.py); the bridge input hides itself
        g.add_html(self.bridge.boot_html())
        self.state = g.add_html(state_html(0, (), ()))
        with g.add_folder("Episodes"):
            tasks = sorted({e.task for e in self._episodes()})
            self.status_filter = g.add_dropdown("Status", ("all",) + STATUSES)
            self.task_filter = g.add_dropdown("Task", ("all", *tasks))
            from collector.format.quality import FLAGS
            self.show_filter = g.add_dropdown("Show", SHOW + tuple(f"flag: {f}" for f in FLAGS),
                                              hint="every episode, your queue (or what is left of it), the ones with "
                                                   "any quality issue, or with one kind of issue")
            self.page = g.add_dropdown("Page", ("1",), hint=f"{PAGE_ROWS} episodes a page")
            self.episode_menu = g.add_dropdown("Episode", (NO_EPISODE,))
            self.progress_info = g.add_markdown("")
            self.table = g.add_html("")
        with g.add_folder("Playback"):
            self.step_slider = g.add_slider("Step", 0, 1, 1, 0, disabled=True)
            self.play_button = g.add_button("Play", hint="play / pause (K)")
            self.speed = g.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.prev_button = g.add_button("Step -1", hint="J")
            self.next_button = g.add_button("Step +1", hint="L")
            self.info = g.add_markdown("Open an episode.")
        self._correction_folder = g.add_folder("Correction")
        with self._correction_folder:
            self.base_info = g.add_markdown("")
            self.boundaries = g.add_multi_slider("Boundaries", 0, 1, 1, (0,), disabled=True,
                                                 hint="drag a boundary: the first step of the next stage")
            self.boundary_menu = g.add_dropdown("Boundary", ("-",))
            self.move_button = g.add_button("Move boundary to current step", hint="B")
            who = self.viewer.annotator_of(self.client)
            # signed in by token: saves carry that name, which the page cannot change
            self.annotator = g.add_text("Annotator", who or "", disabled=who is not None)
            self.changes_info = g.add_markdown("")
            self.save_info = g.add_markdown("")
        with g.add_folder("Review"):
            self.review_info = g.add_markdown("")
            self.note = g.add_text("Note", "", hint="saved with Accept or Reject (under the stage timeline)")
        with g.add_folder("Stages", expand_by_default=False):
            self.stages_info = g.add_markdown("Open an episode to see its task's stages.")
            self.stage_change = g.add_dropdown("Change", ("-",), hint="rename a stage, or merge two adjacent ones, "
                                                                      "in every episode of the task")
            self.stage_name = g.add_text("Stage name", "", hint="the stage's new name, or the merged stage's")
            self.stage_apply = g.add_button("Apply to every episode…", disabled=True)
            self.stage_apply.on_click(lambda _: self.confirm_stage_change())
        self._bridge_input = g.add_text("bridge", self.bridge.nonce)

        self.streams_panel = g.add_panel()
        self._streams_tab = self.streams_panel.add_tab("Streams")
        with self._streams_tab:
            self.action_info = g.add_markdown("")
            self.streams_note = g.add_markdown("*No camera or audio stream in this episode.*", visible=False)
        self.timeline_panel = g.add_panel()
        self._timeline_tab = self.timeline_panel.add_tab("Timelines")
        self.streams_panel.dock_right()
        self.streams_panel.set_width(480)
        # the canvas between the docks has no 3D scene to show: the timelines float over it
        self.timeline_panel.float(x=8, y=8, width=620, height=900)

        self.status_filter.on_update(lambda _: self.refresh_browser())
        self.task_filter.on_update(lambda _: self.refresh_browser())
        self.show_filter.on_update(lambda _: self.refresh_browser())
        self._bridge_input.on_update(lambda e: self._from_page(e.target.value))
        self.annotator.on_update(lambda _: self.refresh_browser())
        self.page.on_update(lambda _: None if getattr(self, "_menu_syncing", False) else self.refresh_browser())
        self.episode_menu.on_update(lambda e: self._menu_opened(e.target.value))
        self.step_slider.on_update(lambda e: self._on_step(int(e.target.value)))
        self.play_button.on_click(lambda _: self.toggle_play())
        self.prev_button.on_click(lambda _: self.nudge(-1))
        self.next_button.on_click(lambda _: self.nudge(+1))
        self.boundaries.on_update(lambda e: self._dragged(e.target.value))
        self.move_button.on_click(lambda _: self.move_boundary_here())
        for label, key, mod, fn in (("Play / pause", "K", None, self.toggle_play),
                                    ("Previous step", "J", None, lambda: self.nudge(-1)),
                                    ("Next step", "L", None, lambda: self.nudge(+1)),
                                    ("Move boundary to current step", "B", None, self.move_boundary_here),
                                    ("Undo label edit", "Z", None, self.undo),
                                    ("Save label revision", "S", "cmd/ctrl", self.save),
                                    ("Next episode", "N", None, lambda: self.open_next(+1)),
                                    ("Previous episode", "P", None, lambda: self.open_next(-1)),
                                    ("Next unreviewed episode (of your queue)", "U", None, self.open_unreviewed),
                                    ("Accept episode (saves edits first)", "A", None, lambda: self.review("accepted")),
                                    ("Reject episode", "R", None, lambda: self.review("rejected"))):
            g.add_command(label, hotkey=key, modifier=mod).on_trigger(lambda _, fn=fn: fn())
        if who is None:
            self._ask_who()

    def _ask_who(self):
        """No anonymous saves: a browser not signed in by token says who is annotating first."""
        g = self.client.gui
        self.viewer.table()
        known = tuple(self.viewer.annotators)
        default = self.viewer.config.annotator
        modal = g.add_modal("Who is annotating?")
        with modal:
            g.add_markdown("Your name goes with every label revision and review you save"
                           + (", and opens your queue." if known else "."))
            mine = [g.add_button(f"I am {who}", color="green") for who in known[:12]]
            name = g.add_text("New name", "" if default in known else default)
            start = g.add_button("Start annotating", color="gray" if known else "green")
            note = g.add_markdown("")

        def begin(who: str):
            who = who.strip()
            if not who:
                note.content = "**Enter your name.**"
                return
            modal.close()
            self.annotator.value = who
            if who in self.viewer.annotators:
                self.show_filter.value = "my queue: left"
            self.refresh_browser()

        for who, button in zip(known, mine):
            button.on_click(lambda _, who=who: begin(who))
        start.on_click(lambda _: begin(name.value))

    # ---------------------------------------------------------------- the page's own messages (workbench.js)
    def _from_page(self, value: str):
        for m in self.bridge.take(value):
            cmd = m["cmd"]
            if cmd == "open":
                if any(r["id"] == m["id"] for r in self.viewer.table()):
                    self.open(m["id"])
            elif cmd == "sort" and m["key"] in SORTS:
                if self.sort == m["key"]:
                    self.descending = not self.descending
                else:
                    self.sort, self.descending = m["key"], SORTS[m["key"]][2]
                self.refresh_browser()
            elif cmd == "seek" and self.media is not None and self.media.n_steps:
                self.playing = False
                self.step_slider.value = min(max(m["step"], 0), self.media.n_steps - 1)
            elif cmd == "move":
                with self.lock:
                    if self.draft is not None and 0 <= m["k"] < len(self.draft.boundaries) \
                            and self.draft.move(m["k"], m["step"]):
                        self._sync_boundary_widgets()
            elif cmd == "size":
                self._fit(m["w"], m["h"])

    def _fit(self, width: int, height: int):
        """Size the panels to the browser window."""
        lay = layout(width, height)
        self.client.gui.main_panel.set_width(lay.control)
        self.streams_panel.set_width(lay.streams)
        x, y, w, h = lay.timeline
        self.timeline_panel.float(x=x, y=y, width=w, height=h)

    # ---------------------------------------------------------------- episode browser
    def _episodes(self):
        with self.viewer.catalog_lock:
            return self.viewer.catalog().episodes()

    def _listed(self) -> list[dict]:
        """The episode table's rows as filtered and sorted on this page."""
        status = None if self.status_filter.value == "all" else self.status_filter.value
        task = None if self.task_filter.value == "all" else self.task_filter.value
        me, show = self.annotator.value.strip(), self.show_filter.value
        rows = [r for r in self.viewer.table() if (status is None or r["status"] == status)
                and (task is None or r["task"] == task)]
        if show == "flagged":
            rows = [r for r in rows if r["score"] > 0]
        elif show.startswith("flag: "):
            rows = [r for r in rows if show[len("flag: "):] in r["raised"]]
        elif show.startswith("my queue"):
            rows = [r for r in rows if me in r["annotators"]]
            if show == "my queue: left":
                rows = [r for r in rows if me not in r["done"]]
        return sort_rows(rows, self.sort, self.descending)

    def refresh_browser(self, follow: bool = False):
        """Redraw one page of the episode table (a large dataset is never sent whole); `follow` turns to the page
        of the open episode."""
        rows = self._listed()
        pages = max(1, -(-len(rows) // PAGE_ROWS))
        ids = [r["id"] for r in rows]
        page = int(self.page.value)
        if follow and self.episode_id in ids:
            page = ids.index(self.episode_id) // PAGE_ROWS + 1
        page = min(max(page, 1), pages)
        numbers = tuple(str(k) for k in range(1, pages + 1))
        self._menu_syncing = True
        try:
            if tuple(self.page.options) != numbers:
                self.page.options = numbers
            if self.page.value != str(page):
                self.page.value = str(page)
        finally:
            self._menu_syncing = False
        shown = rows[(page - 1) * PAGE_ROWS:page * PAGE_ROWS]
        me = self.annotator.value.strip()
        head = (f"Episodes {(page - 1) * PAGE_ROWS + 1}–{(page - 1) * PAGE_ROWS + len(shown)} of {len(rows)} · "
                "click a row to open, a column to sort" if rows else "No episodes match.")
        queues = self.viewer.progress
        mine = queues.get(me)
        line = (f"**Your queue ({me})**: {mine.done} of {mine.assigned} done · " if mine else
                (f"**{me}** has no queue · " if me else "")) + \
            (" · ".join(f"{q.annotator} {q.done}/{q.assigned}" for q in queues.values()) or "no queues (msbot assign)")
        content = f'<div style="font-size:12px;margin:0 0 4px 2px">{head}</div>' + \
            (table_html(shown, self.episode_id, self.sort, self.descending, me) if rows else "")
        if self.table.content != content:
            self.table.content = content
        if self.progress_info.content != line:
            self.progress_info.content = line
        on_page = tuple(r["id"] for r in shown)
        keep = self.episode_id
        options = (NO_EPISODE,) + on_page if keep is None else on_page + ((keep,) if keep not in on_page else ())
        self._menu_syncing = True
        try:
            if tuple(self.episode_menu.options) != options:
                self.episode_menu.options = options
            if keep is not None and self.episode_menu.value != keep:
                self.episode_menu.value = keep
        finally:
            self._menu_syncing = False

    def open_next(self, delta: int):
        """The next (or previous) episode of the table as filtered and sorted."""
        ids = [r["id"] for r in self._listed()]
        if not ids:
            return
        k = ids.index(self.episode_id) + delta if self.episode_id in ids else (0 if delta > 0 else len(ids) - 1)
        if 0 <= k < len(ids):
            self.open(ids[k])

    def open_unreviewed(self):
        """The next episode of your queue you have not done; without a queue, the next unreviewed episode."""
        me = self.annotator.value.strip()
        rows = sort_rows(self.viewer.table(), self.sort, self.descending)
        mine = [r for r in rows if me and me in r["annotators"]]
        todo = [r["id"] for r in mine if me not in r["done"]] if mine else \
            [r["id"] for r in rows if r["status"] == "unreviewed"]
        ids = [r["id"] for r in rows]
        here = ids.index(self.episode_id) if self.episode_id in ids else -1
        later = [i for i in todo if ids.index(i) > here and i != self.episode_id] or \
            [i for i in todo if i != self.episode_id]
        if later:
            self.open(later[0])
        else:
            self.client.add_notification("Nothing left", "Every episode of your queue is done." if mine else
                                         "No unreviewed episode left.", auto_close_seconds=5)

    def _menu_opened(self, value: str):
        if getattr(self, "_menu_syncing", False) or value == NO_EPISODE or value == self.episode_id:
            return
        self.open(value)

    # ---------------------------------------------------------------- opening
    def open(self, episode_id: str):
        """Show an episode: read its index and labels, lay out its streams and charts, draw step 0."""
        with self.lock:
            self.playing = False
            with self.viewer.catalog_lock:
                cat = self.viewer.catalog()
                row = cat.episode(episode_id)
                path = self.viewer.ds.path_of(row)
            try:
                media = EpisodeMedia(path, self.viewer.config.media)
            except UserError as e:
                self.client.add_notification("Cannot open episode", str(e), color="red")
                return
            if self.media:
                self.media.close()
            self.media, self.episode_id, self.task = media, episode_id, row.task
            self.step = 0
            self._shown = self._marked = None
            self.analysis = read_analysis(self.viewer.ds.root, episode_id)
            self._load_labels(start_new_draft=True)
            self._layout_streams()
            self._layout_timelines()
            n = max(media.n_steps - 1, 1)
            self.step_slider.disabled = media.n_steps == 0
            self.step_slider.max = n
            if self.step_slider.value != 0:
                self.step_slider.value = 0
            self._sync_boundary_widgets()
            self._show_review(row)
            if self.episode_menu.value != episode_id:
                self._menu_syncing = True
                try:
                    self.episode_menu.value = episode_id
                finally:
                    self._menu_syncing = False
        self.refresh_browser(follow=True)
        self.request(0)

    def _load_labels(self, start_new_draft: bool):
        """Read every source's newest revision; optionally start a new draft from the preferred one."""
        with self.viewer.catalog_lock:
            cat = self.viewer.catalog()
            revs = cat.revisions(self.episode_id)
            current = cat.current(self.episode_id)
            chain = cat.stage_chain(self.task)
            try:
                self.vocab = self.viewer.ds.stage_vocabulary(self.task)
            except UserError:   # no file of the task can be read: the spec's names are this one's
                from collector.format.stage_vocabulary import StageVocabulary
                self.vocab = StageVocabulary(self.task, 0, self.media.spec.stages)

        def read(r):   # a revision as it reads in the current stages (renamed or merged through the maps)
            return replace(r, labels=cat.labels_in(r, chain=chain)) if r.vocabulary != self.vocab.version else r
        lo = readable_from(chain)
        newest = revs[-1].id if revs else None
        by_source = {}
        for r in revs:
            if r.vocabulary >= lo:
                by_source[r.source] = r
        self.hidden = [r for r in revs if r.vocabulary < lo]
        self.revisions = [read(by_source[s]) for s in ROW_SOURCES if s in by_source]
        current = read(current) if current is not None else None
        self._show_stages()
        n, S = self.media.n_steps, self.vocab.size
        if start_new_draft or self.draft is None:
            self.draft = Draft.start(current.labels if current else None, n, S, newest, current.id if current else None)
        self._newest_seen = newest
        self._seed = current

    def _layout_streams(self):
        g = self.client.gui
        if self._frame is not None:
            self._frame.remove()
            self._frame = None
        m = self.media
        self.streams_note.visible = not m.streams
        if not m.streams:
            return
        label = " · ".join(m.streams) + "".join(
            f"; {s}: spectrogram of the last {m.config.audio_window_s:g} s, low frequencies at the bottom"
            for s in m.audio if s not in m.missing)
        if m.missing:
            label += f" · missing from this episode (the spec lists them): {', '.join(m.missing)}"
        with self._streams_tab:
            self._frame = g.add_image(np.zeros((3, 4, 3), np.uint8), label=label, format="jpeg",
                                      jpeg_quality=m.config.jpeg_quality)

    def _layout_timelines(self):
        g = self.client.gui
        for h in self._timeline_widgets:
            h.remove()
        self._timeline_widgets, self._charts = [], {}
        with self._timeline_tab:
            # stages first: their boundary handles are where the annotator works (workbench.js)
            self._charts["stages"] = g.add_uplot(**stage_chart(self._stage_rows(), self.stages, self.step))
            self._legend = g.add_html(legend_html(self.stages, [name for name, _ in self._stage_rows()]))
            # the correction loop under the stage chart: what changes, then save / undo / accept / reject / next
            self._changes = g.add_markdown(self.changes_info.content)
            bar = g.add_button_group("Labels", tuple(self._bar))
            bar.on_click(lambda e: self._bar[e.target.value]())
            keys = g.add_markdown("<small>keys: J / L step · K play · B boundary to here · Z undo · Ctrl+S save · "
                                  "A accept · R reject · N / P next / previous episode · U next to do</small>")
            self._timeline_widgets += [self._charts["stages"], self._legend, self._changes, bar, keys]
            self._layout_vectors()
            a = self.analysis
            if a is None:
                self._timeline_widgets.append(g.add_markdown(
                    "*No model analysis for this episode* (a trained model writes `analysis/<episode>.npz`)."))
            else:
                self._charts["attention"] = g.add_uplot(**score_chart(
                    self.media.n_steps, a.step, a.attention, a.modalities,
                    lambda j, name: MODALITY_COLOURS.get(name, colour(STAGE_COLOURS, j)),
                    f"attention per modality ({a.model or 'model'})", 0))
                self._charts["gate"] = g.add_uplot(**score_chart(
                    self.media.n_steps, a.step, a.gate, a.stages, lambda j, name: colour(STAGE_COLOURS, j),
                    "stage scores (gate)", 0))
                self._timeline_widgets += [self._charts["attention"], self._charts["gate"]]

    def _layout_vectors(self):
        """The actions (named: a row per action; continuous: a line per element), then the state and any vector
        sensor, a chart each; a vector the spec lists that the file lacks is said in words."""
        g, m, spec = self.client.gui, self.media, self.media.spec
        if m.discrete:
            self._charts["actions"] = g.add_uplot(**action_chart(m.actions, [a.name for a in spec.actions], 0))
            self._timeline_widgets.append(self._charts["actions"])
        charts = ([] if m.discrete else ["action"]) + m.vectors if m.n_steps else []
        for stream in charts:
            vec = declaration(spec, stream)
            title = f"{stream} (each element over its own range)"
            self._charts[f"vector:{stream}"] = chart = g.add_uplot(**vector_chart(
                m.vector(stream), m.vector_names(stream), m.vector_units(stream), title, 0,
                highlight=vec.gripper if vec is not None else None))
            self._timeline_widgets.append(chart)
        lacking = [v for v in m.missing if v == "state" or spec.kind(v) == "vector"]
        if lacking:
            self._timeline_widgets.append(g.add_markdown(
                f"**Missing from this episode** (the spec lists them): {', '.join(f'`/{v}`' for v in lacking)}"))

    def _stage_rows(self) -> list[tuple[str, list[int]]]:
        rows = [("edit" + (" (unsaved)" if self.draft.dirty else ""), self.draft.labels)]
        for r in self.revisions:
            if len(r.labels) == self.media.n_steps:
                rows.append((f"{r.source} #{r.id} {r.author}", r.labels))
        return rows

    # ---------------------------------------------------------------- playback
    def _on_step(self, step: int):
        self.step = step
        self.request(step)

    def request(self, step: int):
        with self._wake:
            self._want = step
            self._wake.notify()

    def _render_loop(self):
        """Jobs by priority: show the newest wanted step; move the charts' marker when due; warm the caches."""
        prefetched = None
        while self.alive:
            with self._wake:
                while True:
                    if not self.alive:
                        return
                    due = self._marker_due()
                    if self._want is not None:
                        job = "show"
                    elif due is not None and due <= 0:
                        job = "mark"
                    elif self._shown is not None and prefetched != self._shown:
                        job = "prefetch"
                    else:
                        self._wake.wait(0.5 if due is None else due)
                        continue
                    break
                step, self._want = self._want, None
            try:
                if job == "show":
                    self._show(step)
                elif job == "mark":
                    self._mark_now()
                else:
                    prefetched = self._shown
                    self._prefetch(prefetched)
            except Exception as e:   # a damaged frame must not kill the session
                self.client.add_notification("Cannot show step", f"{type(e).__name__}: {e}", color="red",
                                             auto_close_seconds=5)

    def _show(self, step: int):
        """Send the step's picture and action text at once; the marker and step text follow (see _mark_now)."""
        with self.lock:
            m = self.media
            if m is None:
                return
            img = m.composite(step) if self._frame is not None else None
            with self.client.atomic():
                if img is not None:
                    self._frame.image = img
                self.action_info.content = f"**step {step}** · action **{m.action_name(step)}**"
            self.client.flush()
            if self._shown == self._marked:
                self._unmarked_since = time.monotonic()
            self._shown = step

    def _marker_due(self) -> float | None:
        """Seconds until the charts' marker should move to the step shown (<= 0: now), None if it is there."""
        if self._shown is None or self._shown == self._marked or self.media is None:
            return None
        return max(self._marked_at + MARK_EVERY_S, self._unmarked_since + MARK_AFTER_S) - time.monotonic()

    def _prefetch(self, step: int):
        """While no newer step is wanted, warm the caches for the likely next steps (forward scrubbing, playback)."""
        m = self.media
        if m is None:
            return
        for nxt in (step + 1, step - 1):
            if self._want is not None or not 0 <= nxt < m.n_steps:
                return
            m.composite(nxt)
        m.prefetch_audio(step, stop=lambda: self._want is not None or not self.alive
                         or ((due := self._marker_due()) is not None and due <= 0))

    def _step_text(self, step: int) -> str:
        m = self.media
        t = (m.step_time(step) - m.ep.start_ns) / 1e9
        stage = self.stages[self.draft.labels[step]] if m.n_steps else "-"
        return (f"step **{step}** / {m.n_steps - 1} · t = {t:.2f} s of {m.ep.duration_s:.1f} s · "
                f"action **{m.action_name(step)}** · stage (edit) **{stage}**")

    def _mark_now(self):
        """Move the 'now' bar of every chart (the last series) and the step text to the step shown. Every chart
        redraws in the browser for this, so it runs after the picture went out and at most every MARK_EVERY_S."""
        with self.lock:
            if self.media is None:
                return
            step = self._marked = self._shown
            self._marked_at = time.monotonic()
            self._move_marker(step)
            self.info.content = self._step_text(step)

    def _move_marker(self, step: int):
        for chart in self._charts.values():
            data = list(chart.data)
            data[-1] = marker(data[0], step, float(data[-1].min()), float(data[-1].max()))
            chart.data = tuple(data)

    def toggle_play(self):
        if self.media is None or self.media.n_steps == 0:
            return
        self.playing = not self.playing
        if self.playing and self.step >= self.media.n_steps - 1:
            self.step_slider.value = 0
        self.play_button.label = "Pause" if self.playing else "Play"

    def nudge(self, delta: int):
        if self.media is None or self.media.n_steps == 0:
            return
        self.playing = False
        self.play_button.label = "Play"
        with self._nudging:   # read and move the step in one go, or two presses at once move it once
            self.step = min(max(self.step + delta, 0), self.media.n_steps - 1)
            self.step_slider.value = self.step

    def _play_loop(self):
        while self.alive:
            if not self.playing or self.media is None:
                time.sleep(0.05)
                continue
            speed = float(self.speed.value.rstrip("x"))
            time.sleep(1.0 / (self.media.spec.control_hz * speed))
            if not self.playing:
                continue
            if self.step >= self.media.n_steps - 1:
                self.playing = False
                self.play_button.label = "Play"
                continue
            self.step_slider.value = self.step + 1

    # ---------------------------------------------------------------- correction
    def _sync_boundary_widgets(self):
        """Show the draft on the multi-slider and the charts (setting .value fires on_update: guarded)."""
        d, stages = self.draft, self.stages
        self._syncing = True
        try:
            self.boundaries.max = max(d.n_steps, 1)
            self.boundaries.disabled = d.n_steps == 0 or not d.boundaries
            if tuple(self.boundaries.value) != d.boundaries:
                if len(self.boundaries.value) != len(d.boundaries):
                    self._recreate_boundaries()
                else:
                    self.boundaries.value = d.boundaries
            options = tuple(f"{k + 1}: {stages[k]} > {stages[k + 1]}" for k in range(len(d.boundaries)))
            if tuple(self.boundary_menu.options) != (options or ("-",)):
                self.boundary_menu.options = options or ("-",)
        finally:
            self._syncing = False
        seed = self._seed
        self.base_info.content = (
            f"Editing from **{seed.source} #{seed.id}** by {seed.author}" if seed else "No labels yet: editing a guess"
        ) + f" · boundaries {', '.join(map(str, d.boundaries))}" + (" · **unsaved**" if d.dirty else "") + (
            f" · {len(self.hidden)} revision(s) under earlier stages ({self._hidden_stages()}) kept, not shown"
            if self.hidden else "")
        before = boundaries_of(seed.labels, d.num_stages) if seed else None
        changes = describe_changes(before, d.boundaries, stages, d.n_steps)
        text = (f"**Changes from {seed.source} #{seed.id}** (unsaved):\n" + "\n".join(f"- {c}" for c in changes)
                if seed and changes else f"No changes from {seed.source} #{seed.id}." if seed else
                "**Changes**: " + changes[0])
        for widget in (self.changes_info, getattr(self, "_changes", None)):
            if widget is not None and widget.content != text:
                widget.content = text
        state = state_html(d.n_steps, d.boundaries, stages)
        if self.state.content != state:
            self.state.content = state
        if "stages" in self._charts:
            rows = self._stage_rows()
            chart, new = self._charts["stages"], stage_chart(rows, stages, self.step)
            if len(new["series"]) != len(chart.series):    # a source appeared: the rows change
                chart.series, chart.scales, chart.height = new["series"], new["scales"], new["height"]
            chart.data = new["data"]
            self._legend.content = legend_html(stages, [name for name, _ in rows])
        if self.media.n_steps:
            self.info.content = self._step_text(self.step)

    def _recreate_boundaries(self):
        g = self.client.gui
        order = self.boundaries.order
        self.boundaries.remove()
        d = self.draft
        with self._correction_folder:
            self.boundaries = g.add_multi_slider("Boundaries", 0, max(d.n_steps, 1), 1, d.boundaries, order=order,
                                                 hint="drag a boundary: the first step of the next stage")
        self.boundaries.on_update(lambda e: self._dragged(e.target.value))

    def _dragged(self, value):
        if getattr(self, "_syncing", False) or self.draft is None:
            return
        with self.lock:
            if self.draft.set(value, now=time.monotonic(), merge_s=DRAG_MERGE_S):
                self._sync_boundary_widgets()

    def move_boundary_here(self):
        with self.lock:
            if self.draft is None or not self.draft.boundaries:
                return
            label = self.boundary_menu.value
            k = int(label.split(":")[0]) - 1 if label[:1].isdigit() else self.draft.nearest(self.step)
            if self.draft.move(k, self.step):
                self._sync_boundary_widgets()

    def undo(self):
        with self.lock:
            if self.draft is not None and self.draft.undo():
                self._sync_boundary_widgets()

    def save(self) -> bool:
        with self.lock:
            if self.draft is None:
                return False
            author = self.annotator.value.strip()
            if not author:
                self._say("Not saved: enter your name in **Annotator** first.")
                return False
            d = self.draft
            info = {"tool": "msbot view", "boundaries": list(d.boundaries)}
            try:
                with self.viewer.catalog_lock:
                    rev = self.viewer.catalog().add_revision(self.episode_id, d.labels, "human", author,
                                                             parent_id=d.seed_id, info=info,
                                                             expect_newest=d.base_id, vocabulary=self.vocab.version)
            except StaleRevision as e:
                self._offer_reload(str(e))
                return False
            except Exception as e:   # read-only dataset, full disk, a damaged catalog: say so on the page
                self._failed("Not saved", e)
                return False
            d.base_id = d.seed_id = rev.id
            d.saved = d.boundaries
            self._load_labels(start_new_draft=False)
            self._sync_boundary_widgets()
            self._say(f"Saved revision **#{rev.id}** (human, {author}).")
            self.client.add_notification("Saved", f"{self.episode_id}: revision #{rev.id} by {author}",
                                         color="green", auto_close_seconds=3)
        self.viewer.episode_changed(self.episode_id, self, f"{author} saved revision #{rev.id}")
        return True

    def _offer_reload(self, why: str):
        self._say(f"**Not saved**: {why}.")
        g = self.client.gui
        modal = g.add_modal("Not saved: the labels changed")
        with modal:
            g.add_markdown(f"{why}.\n\nReload the newest labels? Your edits stay one **Undo** away, "
                           "so you can re-apply them and save again.")
            reload = g.add_button("Reload newest labels")
            keep = g.add_button("Keep my edits for now", color="gray")

        def do_reload(_):
            modal.close()
            self.reload()

        reload.on_click(do_reload)
        keep.on_click(lambda _: modal.close())

    def reload(self):
        with self.lock:
            with self.viewer.catalog_lock:
                cat = self.viewer.catalog()
                revs = cat.revisions(self.episode_id)
                current = cat.current(self.episode_id)
                labels = cat.labels_in(current) if current else None   # in the current stages
            self.draft.rebase(labels, revs[-1].id if revs else None, current.id if current else None)
            self._load_labels(start_new_draft=False)
            self._sync_boundary_widgets()
            self._say("Reloaded the newest labels; **Undo** brings back your edits.")

    def labels_changed_elsewhere(self, message: str):
        self.client.add_notification("Labels changed", f"{message}. Reload before saving your edits.",
                                     auto_close_seconds=10)
        with self.lock:
            if self.media is not None:
                keep = self.draft
                self._load_labels(start_new_draft=False)
                self.draft = keep
                self._sync_boundary_widgets()

    def _say(self, text: str):
        self.save_info.content = text

    def _failed(self, what: str, e: Exception):
        """A failed write, on the page: in the panel and as a notification (the panel may be folded away)."""
        why = str(e) if isinstance(e, UserError) else f"{type(e).__name__}: {e}"
        self._say(f"**{what}**: {why}")
        self.client.add_notification(what, why, color="red", auto_close_seconds=None)
        print(f"msbot view: {what.lower()} ({self.episode_id}): {why}", file=sys.stderr, flush=True)

    # ---------------------------------------------------------------- the task's stages, for the whole dataset
    @property
    def stages(self) -> tuple[str, ...]:
        return self.vocab.stages if self.vocab is not None else self.media.spec.stages

    def _hidden_stages(self) -> str:
        names = set()
        for r in self.hidden:
            try:
                names.add(" > ".join(self.viewer.ds.stage_vocabulary(self.task, r.vocabulary).stages))
            except UserError:
                pass
        return "; ".join(sorted(names)) or "?"

    def _show_stages(self):
        """The Stages folder: the task's current names and the changes on offer."""
        v = self.vocab
        text = f"Task **{self.task}**: " + " > ".join(f"**{s}**" for s in v.stages) + \
            (f" · stage vocabulary version {v.version} ({v.change})" if v.version else " · the spec's stages")
        if getattr(self, "_stage_message", None):
            text += "\n\n" + self._stage_message
        if self.stages_info.content != text:
            self.stages_info.content = text
        options = tuple(f"rename {s}" for s in v.stages) + \
            tuple(f"merge {a} + {b}" for a, b in zip(v.stages, v.stages[1:]))
        if tuple(self.stage_change.options) != options:
            self.stage_change.options = options
        self.stage_apply.disabled = False

    def _planned_change(self):
        """What the Stages folder asks for: (kind, names, new name, stages after, map), or a UserError."""
        choice, new = self.stage_change.value, self.stage_name.value.strip()
        kind, _, rest = choice.partition(" ")
        if kind not in ("rename", "merge"):
            raise UserError("choose a change first")
        names = [rest] if kind == "rename" else rest.split(" + ")
        if not new:
            raise UserError("enter the " + ("stage's new name" if kind == "rename" else "merged stage's name"))
        stages, mapping = renamed(self.vocab, names[0], new) if kind == "rename" else merged(self.vocab, names, new)
        return kind, names, new, stages, mapping

    def confirm_stage_change(self):
        """Ask before renaming or merging stages in every episode of the task; say what stays as it is."""
        if self.vocab is None or self.episode_id is None:
            return
        author = self.annotator.value.strip()
        try:
            if not author:
                raise UserError("enter your name in Annotator first")
            kind, names, new, stages, _ = self._planned_change()
        except UserError as e:
            self._stage_say(f"**Not changed**: {e}", error=True)
            return
        with self.viewer.catalog_lock:
            n = len(self.viewer.catalog().episodes(task=self.task))
        g = self.client.gui
        title = "Rename a stage" if kind == "rename" else "Merge two stages"
        modal = g.add_modal(f"{title} in all {n} episodes?")
        what = f"Rename **{names[0]}** to **{new}**" if kind == "rename" else \
            f"Merge **{names[0]}** and **{names[1]}** into **{new}**"
        with modal:
            g.add_markdown(f"{what} in every episode of task **{self.task}** ({n} episodes).\n\n"
                           f"Stages now: {' > '.join(self.vocab.stages)}\n\nStages after: {' > '.join(stages)}\n\n"
                           "Every label revision keeps its meaning: the ones saved before read in the new stages, "
                           "and keep their own stage names.")
            yes = g.add_button(title, color="green")
            no = g.add_button("Cancel", color="gray")

        def apply(_):
            modal.close()
            self.apply_stage_change(kind, names, new, author)
        yes.on_click(apply)
        no.on_click(lambda _: modal.close())

    def apply_stage_change(self, kind: str, names, new: str, author: str):
        version = self.vocab.version
        try:
            with self.viewer.catalog_lock:
                ds = self.viewer.ds
                v = ds.rename_stage(self.task, names[0], new, author, expect_version=version) if kind == "rename" \
                    else ds.merge_stages(self.task, names, new, author, expect_version=version)
        except Exception as e:
            self._stage_say(f"**Not changed**: {e if isinstance(e, UserError) else f'{type(e).__name__}: {e}'}",
                            error=True)
            return
        done = f"renamed {names[0]} to {new}" if kind == "rename" else f"merged {' and '.join(names)} into {new}"
        self.stage_name.value = ""
        self._stage_say(f"**Done**: {done} · stages now {' > '.join(v.stages)} (version {v.version})")
        self.client.add_notification("Stages changed", f"{self.task}: {done} in every episode (version {v.version})",
                                     color="green", auto_close_seconds=5)
        self.viewer.stages_changed(self.task, self, f"{author} {done}")

    def _stage_say(self, text: str, error: bool = False):
        self._stage_message = text
        if self.vocab is not None:
            self._show_stages()
        else:
            self.stages_info.content = text
        if error:
            self.client.add_notification("Stages not changed", text.replace("**Not changed**: ", ""), color="red",
                                         auto_close_seconds=8)

    def stages_changed(self, task: str, message: str | None):
        """A task's stages were renamed or merged: show the new names; an unsaved edit comes along (its labels
        mapped into the new stages, which renames and merges always allow)."""
        with self.lock:
            if self.media is None or task != self.task:
                return
            old, keep = self.vocab.version, self.draft
            self._load_labels(start_new_draft=True)
            with self.viewer.catalog_lock:
                m = stage_map(self.viewer.catalog().stage_chain(task), old, self.vocab.version)
            if keep is not None and keep.dirty and m is not None:
                def mapped(bounds):
                    return m[np.asarray(labels_of(bounds, keep.n_steps), np.int64)]
                self.draft = Draft.start(mapped(keep.boundaries), keep.n_steps, self.vocab.size, keep.base_id,
                                         keep.seed_id)
                self.draft.saved = boundaries_of(mapped(keep.saved), self.vocab.size)
            self._layout_timelines()
            self._sync_boundary_widgets()
        if message:
            self.client.add_notification("Stages changed", f"{message} (task {task})", auto_close_seconds=10)

    # ---------------------------------------------------------------- review
    def _show_review(self, row):
        self.review_info.content = f"Status **{row.status}**" + (f": {row.note}" if row.note else "")

    def review(self, status: str):
        if self.episode_id is None:
            return
        author = self.annotator.value.strip()
        if not author:
            self._failed("Review not saved", UserError("enter your name in Annotator first"))
            return
        if status == "accepted" and self.draft is not None and self.draft.dirty and not self.save():
            return   # accepting accepts the labels on screen: they are saved first, or nothing is accepted
        try:
            with self.viewer.catalog_lock:
                cat = self.viewer.catalog()
                cat.review(self.episode_id, status, author, self.note.value)
                row = cat.episode(self.episode_id)
        except Exception as e:
            self._failed("Review not saved", e)
            return
        self._show_review(row)
        self.viewer.episode_changed(self.episode_id, self, f"{author} marked it {status}")

    def close(self):
        self.alive = False
        self.playing = False
        with self._wake:
            self._wake.notify()
        with self.lock:
            if self.media:
                self.media.close()
                self.media = None

