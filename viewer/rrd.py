"""`msbot export rrd`: one episode as a Rerun recording, with a blueprint laid out like the viewer.

Entities: streams/<name> (every camera by its own name: video, h264 as recorded or h265 / av1 / vp9 as imported, as
a VideoStream and JPEG / PNG frames, both passed through undecoded; depth as lossless 16-bit PNG at the control
rate; audio as its per-chunk RMS level; a vector stream such as the state or a wrench as one named series per
element), actions (named actions: a state lane) or action (a continuous action vector: a series per element),
labels/<source> (stage lanes, one per label source), attention/<modality> and gate/<stage> (the trained model's
scores, when an analysis exists). Two timelines: `time` (seconds since the episode start) and `step` (the control
step in effect).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from collector import Episode
from collector.format.analysis import Analysis
from collector.format.codecs import VIDEO   # h264, h265, av1, vp9: each one Rerun's VideoStream takes

from .media import element_names, named_actions
from .timelines import ACTION_COLOURS, MODALITY_COLOURS, STAGE_COLOURS, VECTOR_COLOURS, colour


@dataclass(frozen=True)
class RrdConfig:
    depth_every_step: bool = True     # depth at the control rate (raw 30 Hz depth would be ~0.5 GB a minute)


def _rgba(hex_colours) -> np.ndarray:
    return np.array([(int(h[1:], 16) << 8) | 0xFF for h in hex_colours], dtype=np.uint32)


def export_rrd(episode_path: str | Path, out: str | Path, labels: dict[str, list[int]] | None = None,
               analysis: Analysis | None = None, config: RrdConfig = RrdConfig(), progress=None,
               stages=None) -> dict:
    """Write the recording; returns {"entities": [...], "frames": n}. `progress(n_done, n_total)` is optional;
    `stages`: the names the labels are in (default: the spec's; a dataset's current ones where they changed)."""
    import rerun as rr
    import rerun.blueprint as rrb

    out = Path(out)
    with Episode(episode_path) as ep:
        spec, meta = ep.spec, ep.meta
        rec = rr.RecordingStream("msbot", recording_id=str(meta.get("episode_id", Path(episode_path).stem)))
        step_ns = ep.times("action") if "action" in ep.streams else np.zeros(0, np.uint64)
        t0 = ep.start_ns

        def at(t_ns: int):
            rec.set_time("time", duration=(int(t_ns) - t0) / 1e9)
            rec.set_time("step", sequence=max(int(np.searchsorted(step_ns, t_ns, side="right")) - 1, 0))

        entities = []
        order = {m: i for i, m in enumerate(spec.modalities)}
        present = sorted((s for s in ep.streams.values() if s.count), key=lambda s: (order.get(s.name, len(order)),
                                                                                       s.name))
        visual = [s for s in present if s.kind in ("image", "depth")]
        audio = [s for s in present if s.kind == "audio"]
        vectors = sorted((s for s in present if s.kind == "vector"), key=lambda s: s.name != "state")
        named = named_actions(ep)
        total = sum(s.count for s in visual + audio + vectors) + len(step_ns)
        frames = [rrb.Spatial2DView(origin=f"streams/{s.name}", name=s.name) for s in visual]
        timelines = [rrb.StateTimelineView(origin="/", contents=["actions", "labels/**"] if named else ["labels/**"],
                                           name="actions and stages" if named else "stages")]
        if not named and len(step_ns):
            timelines.append(rrb.TimeSeriesView(origin="action", name="action"))
        timelines += [rrb.TimeSeriesView(origin=f"streams/{s.name}", name=s.name) for s in vectors]
        if audio:
            timelines.append(rrb.TimeSeriesView(origin="streams", contents=[f"streams/{s.name}" for s in audio],
                                                name="audio level"))
        if analysis is not None:
            timelines += [rrb.TimeSeriesView(origin="attention", name="attention per modality"),
                          rrb.TimeSeriesView(origin="gate", name="stage scores (gate)")]
        blueprint = rrb.Blueprint(rrb.Vertical(rrb.Horizontal(*frames), *timelines), collapse_panels=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        rec.save(tmp, default_blueprint=blueprint)   # the sink first: nothing is buffered in memory
        done = 0
        for s in visual + audio:
            entity = f"streams/{s.name}"
            entities.append(entity)
            last_step = -1
            for sample in _samples(ep, s.name):
                done += 1
                if s.kind == "depth":
                    step = int(np.searchsorted(step_ns, sample.t_ns, side="right")) - 1
                    if config.depth_every_step and step == last_step:
                        continue
                    last_step = step
                    ok, png = cv2.imencode(".png", sample.value)
                    at(sample.t_ns)
                    rec.log(entity, rr.EncodedDepthImage(png.tobytes(), media_type="image/png", meter=1000.0))
                elif s.kind == "image" and sample.codec in VIDEO:   # video as video, not re-encoded
                    if last_step == -1:
                        rec.log(entity, rr.VideoStream(codec=getattr(rr.VideoCodec, sample.codec.upper())),
                                static=True)
                        last_step = 0
                    at(sample.t_ns)
                    rec.log(entity, rr.VideoStream.from_fields(sample=bytes(sample.message.data)))
                elif s.kind == "image":
                    m = sample.message
                    at(sample.t_ns)
                    rec.log(entity, rr.EncodedImage(contents=bytes(m.data), media_type=f"image/{m.format or 'jpeg'}"))
                else:
                    pcm = sample.value.astype(np.float64) / 32768.0
                    at(sample.t_ns)
                    rec.log(entity, rr.Scalars(float(np.sqrt(np.mean(pcm ** 2))) if pcm.size else 0.0))
                if progress and done % 200 == 0:
                    progress(done, total)
        for s in audio:
            rec.log(f"streams/{s.name}", rr.SeriesLines(names=[f"{s.name} RMS"]), static=True)
        for s in vectors:
            t_ns, values = ep.vectors(s.name)
            _series(rec, f"streams/{s.name}", t_ns, values, element_names(ep, s.name, values.shape[1]), at)
            entities.append(f"streams/{s.name}")
            done += len(t_ns)

        if named:
            names = [a.name for a in spec.actions]
            rec.log("actions", rr.StateConfiguration(values=names, colors=_rgba(colour(ACTION_COLOURS, i)
                                                                                for i in range(len(names)))),
                    static=True)
            prev = None
            for i, a in enumerate(ep.actions()):
                if a != prev:
                    at(int(step_ns[i]))
                    rec.log("actions", rr.StateChange(state=spec.action(int(a)).name))
                    prev = a
            entities.append("actions")
        elif len(step_ns):
            values = ep.action_values()
            _series(rec, "action", step_ns, values, element_names(ep, "action", values.shape[1]), at)
            entities.append("action")
        done += len(step_ns)

        names = list(stages or spec.stages)
        stage_colours = _rgba(colour(STAGE_COLOURS, s) for s in range(len(names)))
        for source, labs in (labels or {}).items():
            entity = f"labels/{source}"
            entities.append(entity)
            rec.log(entity, rr.StateConfiguration(values=names, colors=stage_colours), static=True)
            prev = None
            for i, stage in enumerate(labs[:len(step_ns)]):
                if stage != prev:
                    at(int(step_ns[i]))
                    rec.log(entity, rr.StateChange(state=names[int(stage)]))
                    prev = stage

        if analysis is not None:
            for group, names, values, pal in (
                    ("attention", analysis.modalities, analysis.attention,
                     lambda j, n: MODALITY_COLOURS.get(n, colour(STAGE_COLOURS, j))),
                    ("gate", analysis.stages, analysis.gate, lambda j, n: colour(STAGE_COLOURS, j))):
                for j, name in enumerate(names):
                    entity = f"{group}/{name}"
                    entities.append(entity)
                    rec.log(entity, rr.SeriesLines(colors=_rgba([pal(j, name)]), names=[name]), static=True)
                    for step, v in zip(analysis.step, values[:, j]):
                        if 0 <= step < len(step_ns):
                            at(int(step_ns[step]))
                            rec.log(entity, rr.Scalars(float(v)))

        rec.flush()
        rec.disconnect()
    tmp.replace(out)
    return {"entities": entities, "frames": done}


def _series(rec, entity: str, t_ns, values: np.ndarray, names: list[str], at):
    """A vector stream as one named, coloured series per element (Rerun plots each element of Scalars)."""
    import rerun as rr
    rec.log(entity, rr.SeriesLines(names=names, colors=_rgba(colour(VECTOR_COLOURS, j) for j in range(len(names)))),
            static=True)
    for t, row in zip(t_ns, values):
        at(int(t))
        rec.log(entity, rr.Scalars(row))


def _samples(ep: Episode, stream: str, window_s: float = 2.0):
    """A stream's samples in time order, read a window at a time so a long episode never sits in memory."""
    t, end, step = ep.start_ns, ep.end_ns, int(window_s * 1e9)
    while t <= end:
        yield from ep.read(stream, t, t + step)
        t += step
