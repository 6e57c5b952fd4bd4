"""Streaming inference for the 5 Hz control loop.

    policy = Policy.load("runs/pouring-msbot")           # a `msbot train` output directory
    policy.reset({"target_mass_g": 60}, audio_rate=44100)
    obs = env.reset(seed)
    while ...:
        action_id = policy.act(obs["samples"], obs["t"])   # samples since the last call: {stream: [(t_s, value)]}
        step = policy.analysis[-1]                          # per-step attention, gate, stage, latency
        obs, ... = env.step(spec.action(action_id).move())

The inputs are built exactly as trainer/trainset.py builds a training sample (same functions): for each step the
last frame strictly before the action (first frame when none precedes it), stacks of T frames from the steps
i - (T-1-k)·stride, the audio window before the action, the strictly earlier actions. Each frame's encoder token is
cached under its timestamp, so a step encodes only the newest frame of each visual modality. Audio: with the paper's
audio_mode "window" the T pieces move with the action time and are encoded every step (T small 64×48 spectrograms);
with audio_mode "anchored" (trainer/trainset.py) a piece belongs to a step like a frame and is cached too.
`cache=False` re-encodes every input of every stack each step (the reference the streaming path is tested against).
precision: the encoders' arithmetic; "auto" is bf16 where the hardware has it natively (trainer/model.py
resolve_precision), "fp32" reproduces the training-set forward pass (probabilities to 1e-5, tested).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from collector import UserError, parse_task
from collector.format.codecs import stored_look
from collector.format.episode import as_stored
from collector.format.stages import rule_boundaries

from .model import FusionModel, InferenceEncoder, modality_attention, prepare_frames, resolve_precision
from .trainset import Preprocess, TaskInfo, audio_piece, audio_pieces, resize_image


@dataclass
class StepAnalysis:
    step: int
    t: float                       # seconds, the time the action was chosen
    action: int
    probs: list                    # [A] softmax of the logits
    attention: list | None         # [M][T] attention on each token, heads averaged (MS-Bot, MULSA)
    modality_attention: dict | None   # {modality: share of attention}, sums to 1
    gate: list | None              # [S] stage scores (MS-Bot with stage comprehension)
    stage: int | None              # argmax of the gate
    latency_ms: float
    encoded: int                   # frames (and audio pieces) encoded this step


def stored_looks(pre: Preprocess, kinds: dict[str, str]) -> dict:
    """Per image and depth modality, what recording does to a frame, as the training set's episodes stored it
    (pre.stored_as); training sets built before encodings were chosen hold JPEG q90 images and exact depth."""
    chosen = dict(item.split("=", 1) for item in pre.stored_as)
    return {m: stored_look(chosen[m]) if m in chosen else (lambda f, k=k: as_stored(k, f))
            for m, k in kinds.items() if k in ("image", "depth")}


def run_priors(d: dict, cfg) -> dict | None:
    """A run's action frequencies (config.json "action_prior"). A run trained before the per-stage ones were kept
    gets those from its training set while it is still there (the same function of the set and the loss weights)."""
    p = d.get("action_prior")
    root = Path(d.get("trainset", ""))
    if p is None or "by_stage" in p or not (root / "manifest.json").is_file():
        return p
    from .priors import action_priors
    from .trainset import TrainSet
    ts = TrainSet(root)
    return {**p, "by_stage": action_priors(ts, ts.indices("train"), cfg)["by_stage"]}


class Policy:
    def __init__(self, model: FusionModel, info: TaskInfo, pre: Preprocess, spec=None, device="cpu",
                 cache: bool = True, precision: str = "auto", action_prior: dict | None = None):
        self.model = model.to(device).eval()
        self.info, self.pre, self.spec, self.device, self.cache = info, pre, spec, torch.device(device), cache
        self.dtype = resolve_precision(precision, self.device)
        self.precision = "bf16" if self.dtype == torch.bfloat16 else "fp32"
        # the encoders run as frozen copies (BatchNorm folded, channels-last, bf16 where native): the model itself,
        # possibly still training elsewhere, is never changed
        self.encoders = {m: InferenceEncoder(e, self.dtype) for m, e in model.encoders.items()}
        self.kinds = {m: k for m, k, _ in info.modalities}
        self.span = (pre.frames - 1) * pre.stride(info.control_hz) + 1   # steps a stack reaches back
        # live frames (simulator, robot) go through the recording codec, as the training frames did; frames read
        # back from an episode (replay) have been through it already
        self.live = True
        self.looks = stored_looks(pre, self.kinds)
        # a diagnosis of the copycat shortcut: the model reads only the last `history_keep` actions, the older
        # ones as padding (0: none, as at an episode's start); None: the whole history, as trained
        self.history_keep: int | None = None
        # 0: the most likely action (argmax, as the paper acts); T > 0: an action drawn from softmax(logits / T),
        # from a generator seeded per episode (reset's seed), so an evaluation repeats
        self.temperature = 0.0
        # stage index -> a temperature replacing `temperature` in that stage (the stage as stage_now() reads it)
        self.stage_temperature: dict[int, float] = {}
        # tau > 0: act on logits - tau * log(trained / raw action frequency) (priors.py action_priors), taking the
        # loss weights' share back out (not the balanced drawing's); action_prior: the run's config.json "action_prior"
        self.prior_correction = 0.0
        # "all": one shift from the frequencies over every sample; "stage": per stage the decision is taken in, the
        # stage being what the spec's rules make of the actions taken so far (as the training labels were made)
        self.prior_by = "all"
        # stage index -> a tau replacing `prior_correction` in that stage (as stage_temperature does the temperature)
        self.stage_prior: dict[int, float] = {}
        self.action_prior = action_prior
        self.reset()

    @classmethod
    def load(cls, run: str | Path, which: str = "best", device: str = "cpu", cache: bool = True,
             precision: str = "auto") -> "Policy":
        from .config import load_run
        model, cfg, d, info, pre = load_run(run, which, device)
        return cls(model, info, pre, parse_task(d["spec"], f"{run}/config.json#spec"), device, cache, precision,
                   run_priors(d, cfg))

    def logit_shift(self) -> torch.Tensor | None:
        """What prior_correction subtracts from the logits (None: nothing): [A], or with prior_by "stage" or a
        stage_prior [S, A], one row per stage the decision is taken in."""
        tau = torch.tensor(self.prior_correction)
        if self.stage_prior and self.spec is not None:   # a column of taus, one per stage: broadcast to [S, A]
            stages = range(len(self.spec.stages))
            tau = torch.tensor([[self.stage_prior.get(s, self.prior_correction)] for s in stages])
        if not tau.any():
            return None
        p = self.action_prior
        if p is None:
            raise UserError("--prior-correction: this run records no action frequencies (config.json "
                            "action_prior); it was trained before they were kept")
        if self.prior_by == "stage":
            if "by_stage" not in p or self.spec is None:
                raise UserError("--prior-by stage: this run records no per-stage action frequencies (config.json "
                                "action_prior.by_stage) and its training set is gone")
            p = p["by_stage"]
        return tau * (torch.tensor(p["trained"]) - torch.tensor(p["raw"]))

    def stage_now(self) -> int:
        """The stage the spec's rules give the actions taken so far (0 before the first): where the next decision
        is taken, as the per-stage frequencies count it."""
        if not self.actions:
            return 0
        bounds, _, _ = rule_boundaries(self.spec, self.actions)
        return sum(b < len(self.actions) for b in bounds)

    # ------------------------------------------------------------------ episode state
    def reset(self, params: dict | None = None, audio_rate: int = 44100, seed: int = 0):
        """Start a new episode. params: the task parameters (those the model is conditioned on are required);
        seed: of the draws when the policy samples (temperature > 0)."""
        self.draws = torch.Generator().manual_seed(seed)
        self.shift = self.logit_shift()
        params = dict(params or {})
        if self.spec is not None:
            params = self.spec.resolve_params({k: str(v) for k, v in params.items()})
        self.param_idx = self.info.param_indices(params) if self.info.conditioned else []
        self.audio_rate = int(audio_rate)
        self.step = 0
        self.actions: list[int] = []
        self.times: list[int] = []
        self.pending = {m: [] for m, k in self.kinds.items() if k != "audio"}   # frames not yet superseded
        self.pending["pose"] = []
        self.first = {}
        self.chosen = {m: [] for m in self.pending}   # per step: (t_ns, raw value) of the frame picked
        self.tokens: dict[tuple, torch.Tensor] = {}   # (modality, t_ns) -> token
        self.audio: list = []
        self.pieces: dict[int, np.ndarray] = {}      # anchored audio: step time -> log-mel piece
        self.analysis: list[StepAnalysis] = []

    def _receive(self, samples: dict, scale: float):
        for stream, items in samples.items():
            if stream in self.pending:
                for t, v in items:
                    tn = int(round(t * scale))
                    self.pending[stream].append((tn, v))
                    self.first.setdefault(stream, (tn, v))
            elif self.kinds.get(stream) == "audio":
                self.audio += [(int(round(t * scale)), np.asarray(v)) for t, v in items]

    def _pick(self, stream: str, t_ns: int):
        """The last frame strictly before t_ns (the first frame when none precedes it); drops older ones."""
        buf = sorted(self.pending[stream], key=lambda x: x[0])
        before = [i for i, (tn, _) in enumerate(buf) if tn < t_ns]
        if before:
            k = before[-1]
            self.pending[stream] = buf[k:]
            return buf[k]
        self.pending[stream] = buf
        if stream in self.first:
            return self.first[stream]
        if stream == "pose":
            return (t_ns, np.zeros(self.info.pose_dim, np.float32))
        raise UserError(f"no {stream} frame has arrived yet; the policy needs every modality "
                        f"({', '.join(self.kinds)})")

    # ------------------------------------------------------------------ one step
    @torch.inference_mode()
    def act(self, samples: dict, t: float) -> int:
        """Samples since the last call ({stream: [(t_seconds, value)]}) and the time now (seconds) -> action id."""
        return self.act_ns(samples, int(round(t * 1e9)), scale=1e9)

    @torch.inference_mode()
    def act_ns(self, samples: dict, t_ns: int, scale: float = 1.0) -> int:
        start = time.perf_counter()
        self._receive(samples, scale)
        i = self.step
        self.times.append(t_ns)
        for m in self.chosen:
            self.chosen[m].append(self._pick(m, t_ns))
        if self.pre.audio_mode == "anchored":
            for m, kind in self.kinds.items():
                if kind == "audio":
                    self.pieces[t_ns] = audio_piece(self.audio, self.audio_rate, t_ns, self.pre)
        anchors = self.pre.anchors(i, self.info.control_hz)
        tok, encoded = [], 0
        for m, kind in self.kinds.items():
            if kind == "audio" and self.pre.audio_mode == "window":
                pieces = torch.from_numpy(audio_pieces(self.audio, self.audio_rate, t_ns, self.pre))
                tok.append(self.encoders[m](prepare_frames(kind, pieces, self.info, self.pre).to(self.device)))
                encoded += len(pieces)
                continue
            if kind == "audio":   # anchored pieces: one per step, cached under the step's time like a frame
                keys = [self.times[j] for j in anchors]
                if not self.cache or (m, t_ns) not in self.tokens:
                    todo = keys if not self.cache else [t_ns]
                    x = torch.from_numpy(np.stack([self.pieces[tj] for tj in todo]))
                    new = self.encoders[m](prepare_frames(kind, x, self.info, self.pre).to(self.device))
                    self.tokens.update({(m, tj): new[k] for k, tj in enumerate(todo)})
                    encoded += len(todo)
                tok.append(torch.stack([self.tokens[(m, tj)] for tj in keys]))
                continue
            stack = [self.chosen[m][j] for j in anchors]
            todo = [(tn, v) for tn, v in dict(stack).items() if not self.cache or (m, tn) not in self.tokens]
            if todo:
                new = self._encode(m, kind, [v for _, v in todo])
                self.tokens.update({(m, tn): new[k] for k, (tn, _) in enumerate(todo)})
                encoded += len(todo)
            tok.append(torch.stack([self.tokens[(m, tn)] for tn, _ in stack]))
        tok = torch.stack(tok).unsqueeze(0)   # [1, M, T, D]
        batch = {"history": torch.tensor([self._history()], device=self.device),
                 "params": torch.tensor([self.param_idx], dtype=torch.long, device=self.device),
                 "pose": torch.from_numpy(np.stack([np.asarray(self.chosen["pose"][j][1], np.float32)
                                                    [: self.info.pose_dim] for j in anchors]))[None].to(self.device)}
        out = self.model.fuse(tok, batch)
        logits = out["logits"].float().cpu()
        per_stage = (self.shift is not None and self.shift.dim() == 2) or self.stage_temperature
        stage = self.stage_now() if per_stage else None   # the rules' search over the history: once a step
        if self.shift is not None:   # what the policy acts on is what its analysis shows
            out["logits"] = logits = logits - (self.shift[stage] if self.shift.dim() == 2 else self.shift)
        temperature = self.stage_temperature.get(stage, self.temperature)
        if temperature > 0:
            p = torch.softmax(logits / temperature, 1)
            action = int(torch.multinomial(p, 1, generator=self.draws))
        else:
            action = int(logits.argmax(1))
        self._forget(i)
        self.actions.append(action)
        self.step += 1
        self.analysis.append(self._analyse(i, t_ns, action, out, encoded, time.perf_counter() - start))
        return action

    def _encode(self, m: str, kind: str, frames: list) -> torch.Tensor:
        if self.live:
            frames = [self.looks[m](np.asarray(f)) for f in frames]
        x = torch.from_numpy(np.stack([resize_image(np.asarray(f), self.pre) for f in frames]))
        if kind == "depth":
            x = x.to(torch.int32)
        return self.encoders[m](prepare_frames(kind, x.to(self.device), self.info, self.pre))

    def _history(self) -> list[int]:
        keep = self.pre.history if self.history_keep is None else min(self.history_keep, self.pre.history)
        h = self.actions[-keep:] if keep else []
        return [-1] * (self.pre.history - len(h)) + h

    def _forget(self, i: int):
        """Keep only what later stacks can still reach: the frames chosen in the last `span` steps."""
        old = i - self.span + 1
        if old < 0:
            return
        live = set()
        for m in self.chosen:
            for j in range(max(0, old), i + 1):
                live.add((m, self.chosen[m][j][0]))
            if old > 0:
                self.chosen[m][old - 1] = None   # never looked at again (stacks reach back at most span-1 steps)
        live |= {(m, self.times[j]) for m, k in self.kinds.items() if k == "audio" for j in range(old, i + 1)}
        self.pieces = {tj: p for tj, p in self.pieces.items() if tj >= self.times[old]}
        self.tokens = {k: v for k, v in self.tokens.items() if k in live}
        cut = self.times[i] - int(round(self.pre.window_s * 1e9)) - int(1e9)
        self.audio = [c for c in self.audio if c[0] >= cut]

    def _analyse(self, i, t_ns, action, out, encoded, seconds) -> StepAnalysis:
        probs = torch.softmax(out["logits"][0], -1).tolist()
        attn = mod = None
        if out["attn"] is not None:
            M = len(self.kinds)
            attn = out["attn"][0].mean(0).reshape(M, -1).tolist()
            mod = dict(zip(self.kinds, modality_attention(out["attn"], M)[0].tolist()))
        gate = out["gate"][0].tolist() if out["gate"] is not None else None
        return StepAnalysis(i, t_ns / 1e9, action, probs, attn, mod, gate,
                            int(np.argmax(gate)) if gate is not None else None, seconds * 1e3, encoded)

    def analysis_json(self) -> str:
        """Every step's analysis so far, as a JSON document (for evaluation files and the viewer)."""
        return json.dumps({"modalities": list(self.kinds), "precision": self.precision, "stages": list(self.spec.stages) if self.spec else None,
                           "actions": [a.name for a in self.spec.actions] if self.spec else None,
                           "steps": [asdict(s) for s in self.analysis]})


def replay(policy: Policy, episode, params: dict | None = None) -> list[int]:
    """Run the policy over a recorded episode (an open collector Episode), delivering at each action the samples
    captured since the previous one (up to and including the action's time, as the simulator does)."""
    streams = [m for m in policy.kinds if m in episode.streams] + (["pose"] if "pose" in episode.streams else [])
    rate = 44100
    data = episode.read_many(streams)
    for m, k in policy.kinds.items():
        if k == "audio" and data.get(m):
            rate = data[m][0].message.sample_rate
    policy.reset(params if params is not None else episode.meta.get("parameters", {}), audio_rate=rate)
    policy.live = False   # these frames were decoded from the recording: no second pass through the codec
    pos = {s: 0 for s in streams}
    out = []
    try:
        for a in episode.read("action"):
            batch = {}
            for s in streams:
                items, k = data[s], pos[s]
                j = k
                while j < len(items) and items[j].t_ns <= a.t_ns:
                    j += 1
                batch[s] = [(x.t_ns, x.value) for x in items[k:j]]
                pos[s] = j
            out.append(policy.act_ns(batch, a.t_ns))
    finally:
        policy.live = True
    return out
