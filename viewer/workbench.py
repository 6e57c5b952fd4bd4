"""The workbench's page parts that Viser's widgets lack: the script (static/workbench.js) and what it exchanges with
the server, the clickable and sortable episode table, and panel sizes that follow the window.

The script reaches the server through a hidden text input, the bridge: its value is JSON {"nonce", "messages"}, a
list of the script's recent messages with sequence numbers (see workbench.js). `Bridge.take` returns the ones not
seen yet, each checked field by field: the page is ours, but a message is still input.
"""
from __future__ import annotations

import html
import json
import secrets
from dataclasses import dataclass
from importlib import resources

# a 1x1 GIF: its onload runs the script once the HTML is in the page (innerHTML does not run <script> elements);
# the code travels in a hidden textarea, whose value is the text with its HTML escapes undone
_PIXEL = "data:image/gif;base64,R0lGODlhAQABAIAAAAAAAP///yH5BAEAAAAALAAAAAABAAEAAAIBRAA7"
COMMANDS = {"open": {"id": str}, "sort": {"key": str}, "seek": {"step": int}, "move": {"k": int, "step": int},
            "size": {"w": int, "h": int}}


def script() -> str:
    return resources.files("viewer").joinpath("static/workbench.js").read_text()


class Bridge:
    def __init__(self):
        self.nonce = "msbot-bridge-" + secrets.token_hex(8)
        self.seen = 0

    def boot_html(self) -> str:
        """The element that carries the nonce and starts the script."""
        code = html.escape(script())
        return (f'<div class="msbot-boot" data-bridge="{self.nonce}" style="display:none"></div>'
                f'<textarea id="msbot-workbench-js" style="display:none">{code}</textarea>'
                f'<img alt="" src="{_PIXEL}" style="display:none" onload="var t=document.getElementById('
                f'\'msbot-workbench-js\');if(t){{if(!window.__msbotWorkbench)new Function(t.value)();t.remove()}}">')

    def take(self, value: str) -> list[dict]:
        """The new, well-formed messages in a bridge value (others are dropped)."""
        try:
            got = json.loads(value)
        except (ValueError, TypeError):
            return []
        if not isinstance(got, dict) or got.get("nonce") != self.nonce or not isinstance(got.get("messages"), list):
            return []
        out = []
        for m in got["messages"]:
            if not isinstance(m, dict) or not isinstance(m.get("seq"), int) or m["seq"] <= self.seen:
                continue
            fields = COMMANDS.get(m.get("cmd"))
            if fields is None or any(not isinstance(m.get(k), t) or isinstance(m.get(k), bool)
                                     for k, t in fields.items()):
                continue
            self.seen = max(self.seen, m["seq"])
            out.append(m)
        return out


def state_html(n_steps: int, boundaries, stages) -> str:
    """What the timeline's boundary handles are drawn from."""
    names = html.escape("|".join(stages))
    return (f'<div class="msbot-state" style="display:none" data-steps="{int(n_steps)}" '
            f'data-boundaries="{",".join(str(int(b)) for b in boundaries)}" data-names="{names}"></div>')


@dataclass(frozen=True)
class Layout:
    control: int      # the left panel (filters, episode table, correction)
    streams: int      # the streams' dock on the right
    timeline: tuple[int, int, int, int]   # x, y, width, height of the timelines' window between them


def layout(width: int, height: int) -> Layout:
    """Panel sizes that fill a window of width x height CSS pixels (a 1280x800 laptop up to a wide screen)."""
    width, height = max(int(width), 900), max(int(height), 500)
    control = 360 if width >= 1440 else 320
    streams = min(max(round((width - control) * 0.4), 300), 640)
    return Layout(control, streams, (8, 8, width - control - streams - 16, height - 16))


# ---------------------------------------------------------------- the episode table
SORTS = {   # key -> (header, sort key of a row dict, largest first)
    "recorded": ("episode", lambda r: r["order"], False),
    "task": ("task", lambda r: (r["task"], r["order"]), False),
    "duration": ("s", lambda r: (r["duration"], -r["order"]), True),
    "review": ("review", lambda r: (r["status"], r["order"]), False),
    "annotators": ("annotators", lambda r: (", ".join(r["annotators"]), r["order"]), False),
    "issues": ("issues", lambda r: (r["score"], -r["order"]), True),
}
STATUS_COLOURS = {"accepted": "#2f9e44", "rejected": "#e03131", "unreviewed": "#868e96"}


def sort_rows(rows: list[dict], key: str, descending: bool) -> list[dict]:
    _, fn, _ = SORTS[key]
    return sorted(rows, key=fn, reverse=descending)


def table_html(rows: list[dict], current: str | None, sort: str, descending: bool, me: str) -> str:
    """Rows: dicts with id, order, task, duration, status, annotators, done (by whom), issues, score."""
    th = "position:sticky;top:0;background:#f1f3f5;padding:3px 4px;text-align:left;cursor:pointer;" \
         "white-space:nowrap;border-bottom:1px solid #ced4da"
    heads = ""
    for key in ("recorded", "task", "duration", "review", "annotators", "issues"):
        label = SORTS[key][0] + ((" ▼" if descending else " ▲") if key == sort else "")
        heads += f'<th data-sort="{key}" style="{th}" title="sort by {key}">{html.escape(label)}</th>'
    body = []
    for r in rows:
        here = r["id"] == current
        style = "cursor:pointer;border-bottom:1px solid #f1f3f5;" + ("background:#d0ebff;" if here else "")
        who = []
        for a in r["annotators"]:
            mark = "✓" if a in r["done"] else ""
            who.append(f"<b>{html.escape(a)}</b>{mark}" if a == me else html.escape(a) + mark)
        issues = "; ".join(r["issues"])
        dot = "#e03131" if r["score"] >= 2 else "#f08c00" if r["score"] > 0 else "#ced4da"
        # ids are TASK-DATE-TIME-NNN: the task has its own column
        short = r["id"][len(r["task"]) + 1:] if r["id"].startswith(r["task"] + "-") else r["id"]
        body.append(
            f'<tr data-episode="{html.escape(r["id"])}" style="{style}" title="{html.escape(r["id"])}: click to open">'
            f'<td style="padding:2px 4px;font-family:monospace;white-space:nowrap">{html.escape(short)}</td>'
            f'<td style="padding:2px 4px">{html.escape(r["task"])}</td>'
            f'<td style="padding:2px 4px;text-align:right">{r["duration"]:.0f}</td>'
            f'<td style="padding:2px 4px;color:{STATUS_COLOURS.get(r["status"], "#000")}">{r["status"]}</td>'
            f'<td style="padding:2px 4px">{", ".join(who) or "-"}</td>'
            f'<td style="padding:2px 4px;max-width:120px;overflow:hidden;text-overflow:ellipsis;white-space:nowrap" '
            f'title="{html.escape(issues)}"><span style="display:inline-block;width:8px;'
            f'height:8px;border-radius:4px;background:{dot};margin-right:4px"></span>'
            f'{html.escape(issues) or "-"}</td></tr>')
    return ('<div class="msbot-episodes" style="max-height:340px;overflow:auto;font-size:11.5px;'
            'border:1px solid #e9ecef;border-radius:4px"><table style="border-collapse:collapse;width:100%">'
            f'<thead><tr>{heads}</tr></thead><tbody>{"".join(body)}</tbody></table></div>')
