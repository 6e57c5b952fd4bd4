"""An episode's control steps without its media: what labelling reads of an episode, in a small file of its own.

In an episode file the /action messages share their MCAP chunks with video, depth and audio, so reading the actions
alone decompresses the whole file (25 ms for a 30 s pouring take at the simulator's full sensor sizes, against well
under a millisecond for its steps file). The steps file holds, per control step (one per /action message, N):

  t_ns     int64 [N]       the step's time (its /action message's log time)
  actions  int64 [N]       the named action's id (Episode.actions)
  values   float64 [N, D]  the action as a vector: the continuous action vector, else the named action's move
                           (Episode.action_values)
  moves    float64 [N, 4]  each /action message's measured `move` [dx, dy, dz m, dphi rad]
  state    float64 [N, S]  the newest /state vector at or before the step's time (the first state for the steps
                           before it), where the episode has a state

and the task spec the episode stores. A view the episode cannot give (a continuous action has no id; vectors of
different lengths) keeps the reason instead, raised as the same EpisodeError the Episode raises when it is asked for.

File: DATASET/steps/<episode file name>.steps: a line "msbot.steps", the length of a JSON header (8 bytes, little
endian), the header (version, the episode file's size and mtime, the spec, the reasons, each array's dtype, shape and
offset), the arrays' bytes, and a CRC-32 of all of it (4 bytes). (numpy's .npz took 2.5 ms to read, 8 arrays of ~0.3
ms each; this takes ~0.05 ms: a 3000-episode dataset reads its steps in a fraction of a second.)

It is derived data, never the record: written when an episode is registered (recording, import, `msbot catalog
rebuild`, which also remakes every missing or stale one) and by any reader that finds it missing, unreadable or stale.
It holds the episode file's size and modification time and is used only while the file still has them (rsync's quick
check; episode files are written once). It is written to a temporary file renamed into place and checked by its CRC
when read, so a writer killed mid-write leaves at most a stray temporary file (swept by the rebuild), and a torn or
foreign file reads as missing and is made again. Deleting the folder loses nothing; a dataset this user may not write
is read from its episode files.
"""
from __future__ import annotations

import json
import math
import os
import threading
import zlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import EpisodeError
from .episode import Episode, Sample, _spec_of

STEPS_DIR = "steps"
MAGIC = b"msbot.steps\n"
VERSION = 1
VIEWS = ("t_ns", "actions", "values", "moves", "state")


@dataclass(eq=False)
class ControlSteps:
    """What labelling reads of one episode, per control step (see the module's docstring). A view the episode cannot
    give raises the Episode's own EpisodeError, naming the episode file."""
    path: Path                    # the episode file
    stamp: tuple[int, int]        # its size and modification time (ns) when read
    views: dict[str, np.ndarray]  # the VIEWS the episode gives
    errors: dict[str, str]        # why a view (or "spec") could not be read: the Episode's message, less its path
    text: str | None              # the task spec's text (None: the episode stores none)

    def _view(self, name: str) -> np.ndarray | None:
        if name in self.errors:
            raise EpisodeError(f"{self.path}: {self.errors[name]}")
        return self.views.get(name)

    def __len__(self) -> int:
        return len(self.views.get("t_ns", ()))

    def times(self) -> np.ndarray:
        """Each step's time (log time, ns)."""
        return self._view("t_ns")

    def actions(self) -> np.ndarray:
        """The named action's id of every step (Episode.actions)."""
        return self._view("actions")

    def action_values(self) -> np.ndarray:
        """Every step's action as a vector (Episode.action_values)."""
        return self._view("values")

    def moves(self) -> np.ndarray:
        """Every step's measured move [dx, dy, dz m, dphi rad], (N, 4)."""
        return self._view("moves")

    def state(self) -> np.ndarray | None:
        """The newest /state vector at each step (N, S); None where the episode has no state."""
        return self._view("state")

    @property
    def spec_text(self) -> str | None:
        if "spec" in self.errors:
            raise EpisodeError(f"{self.path}: {self.errors['spec']}")
        return self.text

    @cached_property
    def spec(self):
        """The task spec the episode was recorded with (as Episode.spec)."""
        if not self.spec_text:
            raise EpisodeError(f"{self.path}: episode metadata has no task spec")
        return _spec_of(self.spec_text, f"{self.path}#spec")


def control_steps(ep: Episode) -> ControlSteps:
    """An open episode's control steps, read from its file (one read of /action and /state)."""
    return read_steps(ep)[0]


def read_steps(ep: Episode, also=()) -> tuple[ControlSteps, dict[str, list[Sample]]]:
    """An episode's control steps, and the samples of the streams named in `also` that it has, in one read."""
    stamp = ep.file_stamp
    got = ep.read_many([s for s in ("action", "state", *also) if s in ep.streams])
    acts = got.get("action")
    views, errors = {}, {}

    def view(name, read):
        try:
            if acts is None:
                ep.times("action")   # raises the Episode's own "no stream" error
            views[name] = read()
        except EpisodeError as e:
            errors[name] = str(e).removeprefix(f"{ep.path}: ")
        except (KeyError, TypeError, ValueError) as e:   # messages of another shape than the format's
            errors[name] = f"unreadable /action or /state messages ({type(e).__name__}: {e})"

    view("t_ns", lambda: np.array([s.t_ns for s in acts], np.int64))
    view("actions", lambda: ep.actions(acts))
    view("values", lambda: ep.action_values(acts))
    view("moves", lambda: _moves(acts))
    if got.get("state") and "t_ns" in views:
        view("state", lambda: _state_at(ep.vectors("state", got["state"]), views["t_ns"]))
    try:
        text = ep.meta.get("spec")
    except EpisodeError as e:
        text, errors["spec"] = None, str(e).removeprefix(f"{ep.path}: ")
    return ControlSteps(ep.path, stamp, views, errors, text), {s: got[s] for s in also if s in got}


def _moves(samples: list[Sample]) -> np.ndarray:
    msgs = [s.message for s in samples]
    if any("move" not in m for m in msgs):
        raise EpisodeError("/action messages without a measured move")
    moves = np.array([m["move"] for m in msgs], np.float64)
    if moves.shape != (len(msgs), 4):
        raise EpisodeError("/action moves that are not [dx, dy, dz, dphi]")
    return moves


def _state_at(stream: tuple[np.ndarray, np.ndarray], t_ns: np.ndarray) -> np.ndarray:
    """The newest state at or before each time; the first state for times before it."""
    t_state, states = stream
    return states[np.maximum(np.searchsorted(t_state, t_ns, side="right") - 1, 0)]


# ---------------------------------------------------------------- the steps file

def steps_file(root: Path, rel: str) -> Path | None:
    """Where the steps file of the episode file at `rel` (relative to the dataset, as the catalog has it) lives;
    None for a file outside the dataset."""
    parts = rel.replace(os.sep, "/").split("/")
    if os.path.isabs(rel) or ".." in parts:
        return None
    if parts[0] == "episodes" and len(parts) > 1:
        parts = parts[1:]
    return Path(root, STEPS_DIR, *parts[:-1], os.path.splitext(parts[-1])[0] + ".steps")


def file_stamp(path: Path) -> tuple[int, int]:
    try:
        st = os.stat(path)
    except OSError as e:
        raise EpisodeError(f"{path}: cannot open ({e.strerror})") from None
    return st.st_size, st.st_mtime_ns


def read_file(sidecar: Path, episode: Path, stamp: tuple[int, int]) -> ControlSteps | None:
    """The steps in a steps file, or None where it is missing, torn, foreign, of another version or stale."""
    try:
        with open(sidecar, "rb") as f:
            data = bytearray(f.read())   # writable: the arrays are views into it, as free to change as a read's
        body = memoryview(data)[:-4]
        if data[:len(MAGIC)] != MAGIC or zlib.crc32(body) != int.from_bytes(data[-4:], "little"):
            return None
        n = int.from_bytes(data[len(MAGIC):len(MAGIC) + 8], "little")
        head = json.loads(bytes(body[len(MAGIC) + 8:len(MAGIC) + 8 + n]))
        if head["version"] != VERSION or tuple(head["stamp"]) != tuple(stamp):
            return None
        at = len(MAGIC) + 8 + n
        views = {name: np.frombuffer(body, dtype, math.prod(shape), at + offset).reshape(shape)
                 for name, (dtype, shape, offset) in head["arrays"].items() if name in VIEWS}
        rows = {len(v) for v in views.values()}
        errors = {str(k): str(v) for k, v in head["errors"].items()}
        text = head["spec"]
        if len(rows) > 1 or not (text is None or isinstance(text, str)):
            return None
    except Exception:   # missing, torn, foreign, of an older layout: whatever is wrong, it is made again
        return None
    return ControlSteps(Path(episode), stamp, views, errors, text)


def write_file(sidecar: Path, steps: ControlSteps) -> bool:
    """Write (by rename) the steps file; False where it cannot be written (a dataset this user may not write, a full
    disk): the steps are then read from the episode file. Not fsynced: a file a power cut lost or tore reads as
    missing and is made again."""
    arrays, blobs, offset = {}, [], 0
    for name, v in steps.views.items():
        v = np.ascontiguousarray(v, v.dtype.newbyteorder("<"))
        arrays[name] = (v.dtype.str, list(v.shape), offset)
        blobs.append(v.tobytes())
        offset += v.nbytes
    head = json.dumps({"version": VERSION, "stamp": list(steps.stamp), "errors": steps.errors, "spec": steps.text,
                       "arrays": arrays}).encode()
    body = MAGIC + len(head).to_bytes(8, "little") + head + b"".join(blobs)
    tmp = sidecar.with_name(f".{sidecar.name}.{os.getpid()}-{threading.get_ident()}.tmp")
    try:
        sidecar.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(body + zlib.crc32(body).to_bytes(4, "little"))
        os.replace(tmp, sidecar)
        return True
    except OSError:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        return False


def load_steps(episode: Path, sidecar: Path | None) -> ControlSteps:
    """The episode's control steps: from its steps file where that is fresh, else read from the episode file (and
    the steps file written)."""
    return _load(episode, sidecar)[0]


def refresh_steps(episode: Path, sidecar: Path | None) -> bool:
    """Make the episode's steps file where it is missing or stale; whether it was made."""
    return _load(episode, sidecar)[1]


def _load(episode: Path, sidecar: Path | None) -> tuple[ControlSteps, bool]:
    if sidecar is not None:
        got = read_file(sidecar, episode, file_stamp(episode))
        if got is not None:
            return got, False
    with Episode(episode) as ep:
        steps, _ = read_steps(ep)
    return steps, sidecar is not None and write_file(sidecar, steps)


def sweep(root: Path):
    """Remove the temporary files of steps-file writers that were killed."""
    for tmp in (Path(root) / STEPS_DIR).rglob(".*.tmp"):
        tmp.unlink(missing_ok=True)
