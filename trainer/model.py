"""MS-Bot, its baselines and its ablations in one file, parameterised by the task (TaskInfo), never by its name.

Every model takes the same batch dict (trainer/trainset.py TrainSet.batch, after `prepare`) and returns
{"logits" [B, A], "gate" [B, S] or None, "attn" [B, heads, M·T] or None, "state" [B, D] or None}.

  encode(modality, frames) -> per-frame tokens  (cached per frame by streaming inference)
  fuse(tokens [B, M, T, D], batch) -> outputs   (the method: MS-Bot, Concat, Du et al., MULSA)

MS-Bot (REFERENCE §1, as the official code builds it): state tokenizer = LSTM over the one-hot action history, its
last output concatenated with the newest token of every modality (and the conditioned task parameters' 64-d
embedding) -> Linear -> z. Gate = softmax(Linear(z.detach())) over the S stages. z* = β·z + (1−β)·Σ_j g_j·stage_j
(the code's form; the paper also divides the sum by S). 8-head cross-attention, query z*, keys/values the M×T tokens
(plus a learned embedding of each token's modality and time). In training, each sample's attention is replaced by
the uniform 1/(M·T) with probability p ("blur"). Head: MLP 128->128->128->A with the parameter embedding at its input.
Every method can add a progress head (`progress`, not in the paper): a linear readout of the action head's last hidden
layer trained to regress the steps until the stage ends, a dense target for the one step per episode that ends it.
Ablations, each removing one more (paper Table 2): no_blur; no_stage (no gate, no stage tokens: query z);
no_state (no history either: the query is a learned token).
"""
from __future__ import annotations

import copy
import functools
import math
import warnings
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from collector import UserError

METHODS = ("msbot", "concat", "du", "mulsa")
ABLATIONS = ("no_blur", "no_stage", "no_state")


@dataclass
class ModelConfig:
    method: str = "msbot"
    ablate: str | None = None          # MS-Bot only: no_blur | no_stage | no_state
    encoder: str = "resnet18"          # resnet18 | small
    pretrained: str | None = None      # a torchvision ResNet-18 state-dict file
    dim: int = 128
    heads: int = 8
    param_dim: int = 64
    beta: float = 0.5
    blur_p: float = 0.25
    small_width: int = 16              # channels of the small CNN's first layer (doubling per layer, 4 layers)
    keypoints: bool = False            # the small CNN adds spatial-softmax keypoints to its pooled features
    downsample: int = 1                # average-pool the cropped frames by this factor (small preset: 2, 64x48)
    # MS-Bot: in training, hide the action history (as at an episode's start) from this share of the samples, so
    # the policy cannot act by repeating its last moves alone (ChauffeurNet's past-motion dropout against the
    # copycat shortcut); at inference the history is always given
    history_dropout: float = 0.0
    # an auxiliary head on the action head's last hidden layer regresses the steps until the stage ends (loss
    # progress_weight): a dense target for what the one stage-ending step per episode decides (pouring: how much
    # is still to pour); the actions are chosen as without it
    progress: bool = False
    # MS-Bot: the fused output adds its query (z*), as a transformer block's residual does (not in the paper's
    # code): the head then sees the state token (history, newest tokens) itself, not only what the query attends to
    residual: bool = False
    # MS-Bot: how many of each modality's newest tokens the state tokenizer concatenates with the history (the
    # paper's code: 1, the newest); up to the T frames of the stack (not in the paper)
    state_window: int = 1

    def check(self):
        if self.method not in METHODS:
            raise UserError(f"--method {self.method!r}: choose one of {', '.join(METHODS)}")
        if self.ablate is not None and self.ablate not in ABLATIONS:
            raise UserError(f"--ablate {self.ablate!r}: choose one of {', '.join(ABLATIONS)}")
        if self.ablate and self.method != "msbot":
            raise UserError(f"--ablate applies to msbot only, not {self.method}")
        if self.encoder not in ("resnet18", "small"):
            raise UserError(f"model.encoder {self.encoder!r}: choose resnet18 or small")
        if self.dim % self.heads:
            raise UserError(f"model.dim {self.dim} is not divisible by model.heads {self.heads}")
        if not 0 <= self.history_dropout < 1:
            raise UserError(f"model.history_dropout {self.history_dropout}: must be at least 0 and below 1")
        if self.history_dropout and (self.method != "msbot" or not self.state):
            raise UserError("model.history_dropout applies to MS-Bot with its state tokenizer (no other model "
                            "reads the action history)")
        if self.state_window < 1:
            raise UserError(f"model.state_window {self.state_window}: must be at least 1")
        if self.state_window != 1 and (self.method != "msbot" or not self.state):
            raise UserError("model.state_window applies to MS-Bot with its state tokenizer")
        if self.residual and self.method != "msbot":
            raise UserError(f"model.residual applies to MS-Bot's cross-attention, not {self.method}")

    # which MS-Bot parts are on
    @property
    def blur(self) -> bool:
        return self.ablate is None

    @property
    def stage(self) -> bool:
        return self.ablate not in ("no_stage", "no_state")

    @property
    def state(self) -> bool:
        return self.ablate != "no_state"


# ---------------------------------------------------------------- input preparation (augmentation in training)

@dataclass
class Augment:
    """Colour jitter (brightness, contrast, saturation) per image modality; depth and audio are never jittered.
    Modalities named in `fixed` are centre-cropped in training too: a camera built into the sensor never moves, and
    where the signal is where the markers sit (gel shear), a random crop shifts them as far as the signal does."""
    jitter: dict[str, tuple[float, ...]] = field(
        default_factory=lambda: {"rgb": (0.2, 0.02, 0.02), "tactile": (0.2, 0.2, 0.2)})
    default: tuple[float, ...] = (0.2, 0.02, 0.02)   # image modalities not named above
    # trained without random crop or colour jitter; None: the task's fixed cameras (spec fixed_cameras), set by train()
    fixed: tuple[str, ...] | None = None

    def of(self, modality: str) -> tuple:
        return tuple(self.jitter.get(modality, self.default))

    def fix(self, modalities) -> None:
        """Train these camera modalities as they are seen: no random crop, no colour jitter (augment.fixed)."""
        self.fixed = tuple(modalities)
        for m in self.fixed:
            self.jitter[m] = (0.0, 0.0, 0.0)


def _gray(x):
    return (0.299 * x[..., 0, :, :] + 0.587 * x[..., 1, :, :] + 0.114 * x[..., 2, :, :]).unsqueeze(-3)


def color_jitter(x: torch.Tensor, strength: tuple, gen=None) -> torch.Tensor:
    """x [B, T, 3, H, W] in [0, 1]; one factor per sample, shared by its T frames (a stack is one view).

    Brightness fb, contrast fc (about the mean grey m) and saturation fs (about each pixel's grey g), applied in that
    order, compose to one affine map, computed in one pass: fs·fc·fb·x + (1 − fs)·fc·fb·g + (1 − fc)·fb·m."""
    b, c, s = strength
    B = x.shape[0]
    shape = (B,) + (1,) * (x.dim() - 1)

    def factor(k):
        return (1 + (torch.rand(B, generator=gen) * 2 - 1) * k).to(x.device).view(shape)
    fb, fc, fs = factor(b), factor(c), factor(s)
    g = _gray(x)
    m = g.mean(dim=(-3, -2, -1), keepdim=True)   # per frame
    return (x * (fs * fc * fb) + g * ((1 - fs) * fc * fb) + m * ((1 - fc) * fb)).clamp_(0, 1)


def crop(x: torch.Tensor, size: tuple, train: bool, gen=None) -> torch.Tensor:
    """x [B, T, ..., H, W]: random crop in training (one window per stack, as MULSA), centre crop otherwise."""
    w, h = size
    H, W = x.shape[-2:]
    if not train:
        top, left = (H - h) // 2, (W - w) // 2
        return x[..., top:top + h, left:left + w]
    tops = torch.randint(0, H - h + 1, (x.shape[0],), generator=gen).tolist()
    lefts = torch.randint(0, W - w + 1, (x.shape[0],), generator=gen).tolist()
    return torch.stack([x[i, ..., t:t + h, l:l + w] for i, (t, l) in enumerate(zip(tops, lefts))])


def prepare_frames(kind: str, x: torch.Tensor, info, pre, train=False, jitter=None, gen=None) -> torch.Tensor:
    """Raw stored frames -> normalised model input: a random crop when `train`, colour jitter when `jitter` is given.
    image: uint8 [..., H, W, 3] -> [..., 3, h, w]; depth: mm [..., H, W] -> [..., 1, h, w]; audio: [..., n_mels, t]
    -> [..., 1, n_mels, t]. Leading dims are [B, T] in training, [N] at inference."""
    if kind == "audio":
        return x.float().unsqueeze(-3)
    x = x.movedim(-1, -3) if kind == "image" else x.unsqueeze(-3)      # [..., C, H, W]
    single = x.dim() == 4                                               # [N, C, H, W]: frames, not stacks
    x = crop(x.unsqueeze(1) if single else x, pre.crop, train, gen).contiguous().float()
    if pre.downsample > 1:   # average-pool the crop: the small configuration's input (trainset.Preprocess)
        lead = x.shape[:-3]
        x = F.avg_pool2d(x.flatten(0, -4), pre.downsample)
        x = x.view(*lead, *x.shape[-3:])
    if kind == "image":
        x = x / 255.0
        if jitter:
            x = color_jitter(x, jitter, gen)
    else:
        lo, hi = info.depth_range_mm
        x = ((x - lo) / (hi - lo)).clamp(0, 1)
    x = (x - 0.5) / 0.5
    return x.squeeze(1) if single else x


def prepare(batch: dict, info, pre, train: bool = False, augment: Augment | None = None, gen=None) -> dict:
    """A TrainSet batch (on any device) -> model inputs. `gen` (a CPU generator) makes augmentation reproducible."""
    out = dict(batch)
    for m, kind, _ in info.modalities:
        jitter = augment.of(m) if (augment and kind == "image") else None
        moved = train and not (augment and m in (augment.fixed or ()))
        out[m] = prepare_frames(kind, batch[m], info, pre, moved, jitter if train else None, gen)
    return out


# ---------------------------------------------------------------- encoders

class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNet18(nn.Module):
    """ResNet-18 without its classifier; parameter names match torchvision's, so its state dicts load."""
    out_dim = 512

    def __init__(self, in_channels=3):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        widths = (64, 128, 256, 512)
        cin = 64
        for i, w in enumerate(widths):
            setattr(self, f"layer{i + 1}", nn.Sequential(BasicBlock(cin, w, 1 if i == 0 else 2), BasicBlock(w, w, 1)))
            cin = w

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return x.mean(dim=(2, 3))

    def load_torchvision(self, path: str):
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:   # noqa: BLE001 - any unreadable file is the user's to fix
            raise UserError(f"{path}: not a readable torch state dict ({type(e).__name__})") from None
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        w = state.get("conv1.weight")
        if w is not None and w.shape[1] != self.conv1.in_channels:
            state["conv1.weight"] = w.sum(dim=1, keepdim=True)   # 1-channel input (audio, depth): sum the RGB filters
        missing, unexpected = self.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise UserError(f"{path}: not a ResNet-18 state dict (missing {len(missing)}, unexpected "
                            f"{len(unexpected)} keys, e.g. {(list(missing) + list(unexpected))[0]})")


class SmallCNN(nn.Module):
    """Four stride-2 conv-BN-ReLU layers: a CPU-sized stand-in for dry runs. Its features are the channels' means and,
    with keypoints, each channel's spatial-softmax expected (x, y) position (Levine et al. 2016, as visuomotor
    policies use): average pooling alone cannot say where something is, and aligning a peg is a matter of where."""

    def __init__(self, in_channels=3, width=16, keypoints=True):
        super().__init__()
        layers, cin = [], in_channels
        for i in range(4):
            cout = width * 2 ** i
            layers += [nn.Conv2d(cin, cout, 5 if i == 0 else 3, 2, 2 if i == 0 else 1, bias=False),
                       nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
            cin = cout
        self.net = nn.Sequential(*layers)
        self.keypoints = keypoints
        self.out_dim = cin * (3 if keypoints else 1)
        if keypoints:
            self.temperature = nn.Parameter(torch.ones(()))

    def forward(self, x):
        f = self.net(x)
        mean = f.mean(dim=(2, 3))
        if not self.keypoints:
            return mean
        N, C, h, w = f.shape
        p = torch.softmax(f.reshape(N, C, h * w).float() / self.temperature, -1).view(N, C, h, w)
        ys = torch.linspace(-1, 1, h, device=f.device)
        xs = torch.linspace(-1, 1, w, device=f.device)
        kx, ky = (p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)
        return torch.cat([mean.float(), kx, ky], 1).to(f.dtype)   # the layer after runs in f's precision


class Encoder(nn.Module):
    """One modality: backbone, average pool, Linear -> one D-dim token per frame."""

    def __init__(self, channels: int, cfg: ModelConfig):
        super().__init__()
        if cfg.encoder == "resnet18":
            self.backbone = ResNet18(channels)
            if cfg.pretrained:
                self.backbone.load_torchvision(cfg.pretrained)
        else:
            self.backbone = SmallCNN(channels, cfg.small_width, cfg.keypoints)
        self.proj = nn.Linear(self.backbone.out_dim, cfg.dim)

    def forward(self, x):
        return self.proj(self.backbone(x.contiguous(memory_format=torch.channels_last)))


PRECISIONS = ("auto", "fp32", "bf16")


def resolve_precision(precision: str, device: torch.device) -> torch.dtype:
    """auto: bfloat16 where the hardware computes it natively (CUDA, or a CPU with AVX512-BF16/AMX), else float32."""
    if precision not in PRECISIONS:
        raise UserError(f"--precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return torch.float32
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    return torch.bfloat16 if cpu_bf16_native() else torch.float32


@functools.cache
def cpu_bf16_native() -> bool:
    """Whether oneDNN computes bfloat16 natively here (AVX512-BF16 or AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def cpu_name() -> str:
    """This machine's processor as the OS names it (Linux: /proc/cpuinfo's model name), for the records of runs."""
    import platform
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def arithmetic(dtype: torch.dtype, device: torch.device) -> dict:
    """What a run computed on, for its records: the device (and CPU), its threads and the arithmetic chosen."""
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    return {"device": str(device), "processor": where, "threads": torch.get_num_threads(),
            "precision": "bf16" if dtype == torch.bfloat16 else "fp32",
            "native_bf16": device.type == "cuda" or cpu_bf16_native()}


def run_lstm(lstm: nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    """The LSTM's outputs. Under CPU bf16 autocast without native bf16, oneDNN has no bf16 LSTM ("could not create
    a primitive descriptor"): ATen's own LSTM runs it instead, its matmuls still in bf16 under the autocast."""
    if (x.device.type == "cpu" and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16 and not cpu_bf16_native()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")    # flags() warns about Intel-GPU TF32, which nothing here uses
            with torch.backends.mkldnn.flags(enabled=False):
                return lstm(x)[0]
    return lstm(x)[0]


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Eval-mode BatchNorm folded into the convolution registered just before it (every encoder here registers
    each BatchNorm right after its convolution); the folded layer takes the conv's place, the BN becomes Identity."""
    names = list(module._modules)
    for a, b in zip(names, names[1:] + [None]):
        conv, bn = module._modules[a], module._modules.get(b) if b else None
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.num_features == conv.out_channels:
            module._modules[a] = fuse_conv_bn_eval(conv, bn)
            module._modules[b] = nn.Identity()
        elif conv is not None and not isinstance(conv, nn.BatchNorm2d):
            fold_batchnorm(conv)
    return module


class InferenceEncoder(nn.Module):
    """A frozen copy of one Encoder for the control loop: BatchNorm folded, channels-last memory, `dtype` weights.
    A batch-1 ResNet-18 at 128×96 is bound by reading its 45 MB of weights, so folding, channels-last and bf16
    (half the bytes) cut its latency from ~11.5 ms to ~6 ms on this CPU (bench/infer_latency.py)."""

    def __init__(self, encoder: Encoder, dtype: torch.dtype = torch.float32):
        super().__init__()
        net = copy.deepcopy(encoder).eval()
        self.net = fold_batchnorm(net).to(dtype=dtype, memory_format=torch.channels_last).requires_grad_(False)
        self.dtype = dtype

    def forward(self, x):
        return self.net(x.to(self.dtype).contiguous(memory_format=torch.channels_last)).float()


def mlp(din, dim, dout):
    return nn.Sequential(nn.Linear(din, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dout))


# ---------------------------------------------------------------- models

class FusionModel(nn.Module):
    """Shared parts: per-modality encoders and the conditioned-parameter embedding."""

    def __init__(self, info, cfg: ModelConfig, frames: int):
        super().__init__()
        cfg.check()
        self.info, self.cfg, self.T = info, cfg, frames
        self.modalities = [m for m, _, _ in info.modalities]
        self.M, self.D, self.A, self.S = len(self.modalities), cfg.dim, info.num_actions, info.num_stages
        self.encoders = nn.ModuleDict({m: Encoder(c, cfg) for m, _, c in info.modalities})
        self.params_embed = nn.ModuleList(nn.Embedding(len(values), cfg.param_dim) for _, values in info.conditioned)
        self.cond_dim = cfg.param_dim if len(self.params_embed) else 0
        self.progress = nn.Linear(cfg.dim, 1) if cfg.progress else None

    def readout(self, h: torch.Tensor) -> dict:
        """The action head (every method's is mlp(..., dim, A)) on its input; with `progress`, also the steps until
        the stage ends, in units of LossConfig.progress_cap, read off the hidden layer the logits are read from."""
        hidden = self.head[:-1](h)
        out = {"logits": self.head[-1](hidden)}
        if self.progress is not None:
            out["progress"] = self.progress(hidden).squeeze(1)
        return out

    def encode(self, modality: str, x: torch.Tensor) -> torch.Tensor:
        """Prepared frames [N, C, h, w] -> tokens [N, D]."""
        return self.encoders[modality](x)

    def tokens(self, batch) -> torch.Tensor:
        out = []
        for m in self.modalities:
            x = batch[m]
            B, T = x.shape[:2]
            out.append(self.encode(m, x.reshape(B * T, *x.shape[2:])).view(B, T, -1))
        return torch.stack(out, 1)   # [B, M, T, D]

    def cond(self, batch, B, device):
        if not self.cond_dim:
            return torch.zeros(B, 0, device=device)
        p = batch["params"]
        return sum(e(p[:, i]) for i, e in enumerate(self.params_embed))

    def forward(self, batch) -> dict:
        return self.fuse(self.tokens(batch), batch)

    def fuse(self, tok, batch) -> dict:
        raise NotImplementedError


class MSBot(FusionModel):
    def __init__(self, info, cfg, frames):
        super().__init__(info, cfg, frames)
        D, M, T = self.D, self.M, self.T
        self.token_embed = nn.Parameter(torch.zeros(M * T, D))
        if cfg.state:
            self.lstm = nn.LSTM(self.A, D, batch_first=True)
            self.window = min(cfg.state_window, T)
            self.state_proj = nn.Linear(D + M * self.window * D + self.cond_dim, D)
        else:
            self.query = nn.Parameter(torch.randn(D) * 0.02)
        if cfg.stage:
            self.gate = nn.Linear(D, self.S)
            self.stage_tokens = nn.Parameter(torch.randn(self.S, D) * 0.02)
            self.register_buffer("stage_ready", torch.zeros((), dtype=torch.bool))
        self.q, self.k, self.v, self.o = (nn.Linear(D, D) for _ in range(4))
        self.head = mlp(D + self.cond_dim, D, self.A)

    def state_token(self, tok, batch, cond):
        B = tok.shape[0]
        if not self.cfg.state:
            return self.query.expand(B, -1)
        h = batch["history"]
        onehot = F.one_hot(h.clamp(min=0), self.A).float() * (h >= 0).unsqueeze(-1)   # padding rows are all zero
        if self.training and self.cfg.history_dropout > 0:
            hidden = torch.rand(B, device=h.device) < self.cfg.history_dropout
            onehot = onehot * ~hidden.view(B, 1, 1)            # all padding: what a fresh episode shows
        out = run_lstm(self.lstm, onehot)
        newest = tok[:, :, -self.window:].reshape(B, -1)
        return self.state_proj(torch.cat([out[:, -1], newest, cond], 1))

    def fuse(self, tok, batch):
        B, M, T, D = tok.shape
        cond = self.cond(batch, B, tok.device)
        z = self.state_token(tok, batch, cond)
        gate, query = None, z
        if self.cfg.stage:
            gate = torch.softmax(self.gate(z.detach()), -1)          # gradient truncation: CE cannot move z via g
            if bool(self.stage_ready):
                query = self.cfg.beta * z + (1 - self.cfg.beta) * gate @ self.stage_tokens
        H = self.cfg.heads
        kv = tok.reshape(B, M * T, D) + self.token_embed
        q = self.q(query).view(B, H, 1, D // H)
        k = self.k(kv).view(B, M * T, H, D // H).transpose(1, 2)
        v = self.v(kv).view(B, M * T, H, D // H).transpose(1, 2)
        attn = torch.softmax((q @ k.transpose(-1, -2)).squeeze(2) / math.sqrt(D // H), -1)   # [B, H, N]
        if self.training and self.cfg.blur and self.cfg.blur_p > 0:
            blur = torch.rand(B, device=tok.device) < self.cfg.blur_p
            attn = torch.where(blur.view(B, 1, 1), torch.full_like(attn, 1.0 / (M * T)), attn)
        fused = self.o((attn.unsqueeze(-1) * v).sum(2).reshape(B, D))
        if self.cfg.residual:
            fused = fused + query
        return {**self.readout(torch.cat([fused, cond], 1)), "gate": gate, "attn": attn,
                "state": z if self.cfg.state else None}

    @torch.no_grad()
    def set_stage_tokens(self, means: torch.Tensor, present: torch.Tensor):
        """After warm-up: stage tokens := per-stage mean state token (stages never seen keep their init)."""
        self.stage_tokens.data[present] = means[present].to(self.stage_tokens)
        self.stage_ready.fill_(True)


class Concat(FusionModel):
    """Flatten all M×T tokens (and the parameter embedding) -> MLP."""

    def __init__(self, info, cfg, frames):
        super().__init__(info, cfg, frames)
        self.head = mlp(self.M * self.T * self.D + self.cond_dim, self.D, self.A)

    def fuse(self, tok, batch):
        B = tok.shape[0]
        return {**self.readout(torch.cat([tok.reshape(B, -1), self.cond(batch, B, tok.device)], 1)),
                "gate": None, "attn": None, "state": None}


class Du(FusionModel):
    """Du et al.: an LSTM over the T steps, each step the modalities' tokens and the normalised proprioception."""

    def __init__(self, info, cfg, frames):
        super().__init__(info, cfg, frames)
        self.register_buffer("pose_mean", torch.tensor(info.pose_mean, dtype=torch.float32))
        self.register_buffer("pose_std", torch.tensor(info.pose_std, dtype=torch.float32))
        self.lstm = nn.LSTM(self.M * self.D + info.pose_dim, self.D, batch_first=True)
        self.head = mlp(self.D + self.cond_dim, self.D, self.A)

    def fuse(self, tok, batch):
        B, M, T, D = tok.shape
        pose = (batch["pose"].float() - self.pose_mean) / self.pose_std
        steps = torch.cat([tok.permute(0, 2, 1, 3).reshape(B, T, M * D), pose], -1)
        out = run_lstm(self.lstm, steps)
        return {**self.readout(torch.cat([out[:, -1], self.cond(batch, B, tok.device)], 1)),
                "gate": None, "attn": None, "state": None}


class MULSA(FusionModel):
    """MULSA: self-attention over the M×T tokens with a residual connection, flatten -> MLP."""

    def __init__(self, info, cfg, frames):
        super().__init__(info, cfg, frames)
        self.token_embed = nn.Parameter(torch.zeros(self.M * self.T, self.D))
        self.attn = nn.MultiheadAttention(self.D, cfg.heads, batch_first=True)
        self.head = mlp(self.M * self.T * self.D + self.cond_dim, self.D, self.A)

    def fuse(self, tok, batch):
        B, M, T, D = tok.shape
        x = tok.reshape(B, M * T, D) + self.token_embed
        y, w = self.attn(x, x, x, need_weights=True, average_attn_weights=True)   # w [B, N, N]
        x = x + y
        return {**self.readout(torch.cat([x.reshape(B, -1), self.cond(batch, B, tok.device)], 1)), "gate": None,
                "attn": w.mean(1, keepdim=True), "state": None}


MODELS = {"msbot": MSBot, "concat": Concat, "du": Du, "mulsa": MULSA}


def build_model(info, cfg: ModelConfig, frames: int) -> FusionModel:
    """The method's model, its convolution weights channels-last (the layout oneDNN's CPU kernels run fastest on;
    the encoders convert their input to match)."""
    cfg.check()
    return MODELS[cfg.method](info, cfg, frames).to(memory_format=torch.channels_last)


# ---------------------------------------------------------------- loss

@dataclass
class LossConfig:
    gate_lambda: float = 5.0     # λ (pouring 5; peg: paper 5, official code 10)
    gamma_before: int = 15       # steps before a boundary where the next stage is not penalised (γ)
    gamma_after: int = 15        # steps after a boundary where the previous stage is not penalised (code: 5)
    # The decisions that end a stage (first tilt back, first rotation) are one step per episode. Options for them:
    onset_weight: float = 1.0    # weight of the samples at which a label run begins (the stage-ending action)
    logit_adjust: float = 0.0    # tau: train on logits + tau * log(class prior) (Menon et al. 2021), infer on raw
    # ... and those that end no stage: where a run of a move is stopped on purpose (trainer/metrics.py run_stops:
    # the peg's x run -> -z over the hole, pouring's x run -> pause -> tilt over the target), not a hesitation
    stop_weight: float = 1.0
    # with ModelConfig.progress: the L1 loss weight of the steps-until-the-stage-ends regression, on every sample
    # with a next stage, the steps counted up to progress_cap (10 s at 5 Hz) and scaled by it
    progress_weight: float = 1.0
    progress_cap: int = 50


def progress_target(batch, cap: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(steps until the sample's stage ends, at most `cap`, over `cap`; which samples have a next stage)."""
    return batch["until_next"].clamp(max=cap).float() / cap, batch["stage_next"] >= 0


def progress_error(out: dict, batch, cap: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The progress head's summed absolute error (in units of `cap`) and the count, over the samples with a next
    stage: the loss takes their ratio, the training statistics the sums."""
    y, has_next = progress_target(batch, cap)
    return ((out["progress"].float() - y).abs() * has_next).sum(), has_next.sum()


def penalty_weights(batch, S: int, cfg: LossConfig) -> torch.Tensor:
    """w [B, S]: 1 for stages the gate must not pick; 0 at the true stage and, near a boundary, at its neighbour."""
    stage = batch["stage"]
    B = stage.shape[0]
    w = torch.ones(B, S, device=stage.device)
    w[torch.arange(B), stage] = 0
    near_prev = (batch["stage_prev"] >= 0) & (batch["since_start"] < cfg.gamma_after)
    near_next = (batch["stage_next"] >= 0) & (batch["until_next"] <= cfg.gamma_before)
    w[near_prev.nonzero()[:, 0], batch["stage_prev"][near_prev]] = 0
    w[near_next.nonzero()[:, 0], batch["stage_next"][near_next]] = 0
    return w


def loss_fn(out: dict, batch: dict, cfg: LossConfig,
            log_prior: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """With stop_weight, batch["stop"] flags the stop decisions (TrainSet.batch, trainer/metrics.py stop_flags)."""
    logits = out["logits"]
    if cfg.logit_adjust and log_prior is not None:
        logits = logits + cfg.logit_adjust * log_prior.to(logits)
    ce = F.cross_entropy(logits, batch["action"], reduction="none")
    if cfg.onset_weight != 1.0 or cfg.stop_weight != 1.0:
        w = torch.ones_like(ce)
        if cfg.onset_weight != 1.0:
            onset = (batch["since_start"] == 0) & (batch["stage_prev"] >= 0)
            w = torch.where(onset, cfg.onset_weight, w)
        if cfg.stop_weight != 1.0:
            w = torch.where(batch["stop"].bool(), torch.clamp(w, min=cfg.stop_weight), w)
        ce = (ce * w).sum() / w.sum()
    else:
        ce = ce.mean()
    parts = {"ce": ce.detach()}
    loss = ce
    if out.get("progress") is not None and cfg.progress_weight:
        total, n = progress_error(out, batch, cfg.progress_cap)
        err = total / n.clamp(min=1)
        loss = loss + cfg.progress_weight * err
        parts["progress"] = err.detach()
    if out["gate"] is not None:
        pen = (out["gate"] * penalty_weights(batch, out["gate"].shape[1], cfg)).mean()
        loss = loss + cfg.gate_lambda * pen
        parts["gate"] = pen.detach()
    return loss, parts


def modality_attention(attn: torch.Tensor, M: int) -> torch.Tensor:
    """attn [B, heads, M·T] -> per-modality share [B, M] (heads averaged, time summed)."""
    return attn.mean(1).reshape(attn.shape[0], M, -1).sum(-1)
