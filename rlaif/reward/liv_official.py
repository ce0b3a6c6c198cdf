"""The official LIV weights (Ma et al., 2023; github.com/penn-pal-lab/LIV) as a reward: loader and module.

LIV fine-tunes OpenAI CLIP's ResNet-50. This module holds our own plain-torch
CLIP (a "modified" ResNet with attention pooling, and the causal text
transformer) whose parameter names and shapes match CLIP's, so LIV's state
dict loads into it strictly; the architecture is read from the state dict's
shapes (as CLIP's ``build_model`` does), so LIV's RN50 and a tiny test
checkpoint go through the same code. The reward is LIV's: the cosine
similarity (LIV's ``sim`` with ``metric="cos"``) between the frame's image
embedding and the goal's embedding, the goal being goal frames (image goal) or
the task's text (language goal).

Why a CLIP of our own: ``open_clip`` (or OpenAI's ``clip``) would be the usual
choice, but both import torchvision, and torchvision's registry wheel fails
to load against the CPU torch build this project installs (``operator
torchvision::nms does not exist``, tried as a new user would). The module is
about 250 lines, its key layout is CLIP's, and its tests load tiny
checkpoints with the official layout strictly.

Preprocessing follows LIV's tensor path (``LIV.forward`` on a tensor): pixels
in [0, 1], ``Resize(224)`` (bilinear, no antialiasing: what LIV's
``antialias=None`` meant on tensors; frames smaller than 224 are upsampled, where
antialiasing does nothing), ``CenterCrop(224)``, CLIP's mean/std normalisation.

Using the real weights
----------------------
The weights cannot be downloaded here; a user who has them passes the file:
LIV's released ResNet-50 checkpoint is ``~/.liv/resnet50/model.pt`` after
``liv.load_liv()`` (Hugging Face ``jasonyma/LIV``, file ``model.pt``: keys
``module.model.*`` under ``'liv'``), and a LIV fine-tuning run writes
``snapshot.pt`` (keys ``model.*`` under ``'liv'``); both load::

    from rlaif.reward import OfficialLIVReward, RewardModelTransform
    reward = OfficialLIVReward.from_checkpoint(
        "~/.liv/resnet50/model.pt",
        goal_text="reach the goal position",
        tokenizer="/path/to/clip-tokenizer",  # a local transformers CLIPTokenizer directory
    )
    # or goal frames: OfficialLIVReward.from_checkpoint(path, goal_frames=frames)  # uint8 [K, 3, H, W]
    env = TransformedEnv(make_metaworld_env("reach", image_size=84), RewardModelTransform(reward))

CLIP's BPE vocabulary is not bundled with this package: for a text goal, pass
either the token ids (``clip.tokenize([text])`` from CLIP's or LIV's repo, which
ship the vocabulary) or a local directory holding a transformers
``CLIPTokenizer`` (e.g. a copy of ``openai/clip-vit-base-patch32``'s tokenizer
files, made where the hub is reachable). On one thread of the 2-core CPU
machine the RN50 forward at 224x224 costs about 0.25 s per frame, so here this
reward suits offline evaluation (reward quality) more than online RL. Results computed with these weights should say
"official LIV (RN50)"; :mod:`rlaif.reward.liv` is the compact LIV trained here.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from rlaif.utils.image import CLIP_MEAN, CLIP_STD

__all__ = ["LIVCLIPConfig", "LIVCLIP", "load_liv_official", "tokenize", "OfficialLIVReward"]

_REQUIRED = ("visual.conv1.weight", "visual.layer1.0.conv1.weight", "visual.attnpool.positional_embedding",
             "visual.attnpool.c_proj.weight", "token_embedding.weight", "positional_embedding", "ln_final.weight",
             "text_projection")
_SCALARS = ("input_resolution", "context_length", "vocab_size")  # ints some CLIP state dicts carry; not weights


@dataclass
class LIVCLIPConfig:
    """CLIP's ResNet architecture; :meth:`from_state_dict` reads it off a checkpoint (RN50: the defaults)."""

    embed_dim: int = 1024
    """Width of the joint image-text embedding."""
    image_resolution: int = 224
    """Input side; the attention pool's grid is ``image_resolution // 32``."""
    vision_layers: tuple[int, int, int, int] = (3, 4, 6, 3)
    """Bottleneck blocks per ResNet stage."""
    vision_width: int = 64
    """Stem width; stage ``i`` has ``width * 2**i`` planes, the pooled features ``width * 32``."""
    context_length: int = 77
    """Text positions."""
    vocab_size: int = 49408
    """Token vocabulary."""
    transformer_width: int = 512
    """Text transformer width (heads of 64 channels)."""
    transformer_layers: int = 12
    """Text transformer blocks."""

    @property
    def vision_heads(self) -> int:
        return self.vision_width * 32 // 64

    @property
    def transformer_heads(self) -> int:
        return self.transformer_width // 64

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> "LIVCLIPConfig":
        """The architecture whose parameters have these names and shapes (unprefixed CLIP keys)."""
        def count(prefix: str) -> int:
            return len({k[len(prefix):].split(".")[0] for k in state if k.startswith(prefix)})

        grid = round((state["visual.attnpool.positional_embedding"].shape[0] - 1) ** 0.5)
        if grid * grid + 1 != state["visual.attnpool.positional_embedding"].shape[0]:
            raise ValueError("visual.attnpool.positional_embedding does not hold a square grid plus one token")
        return cls(
            embed_dim=state["text_projection"].shape[1],
            image_resolution=grid * 32,
            vision_layers=tuple(count(f"visual.layer{i}.") for i in (1, 2, 3, 4)),
            vision_width=state["visual.layer1.0.conv1.weight"].shape[0],
            context_length=state["positional_embedding"].shape[0],
            vocab_size=state["token_embedding.weight"].shape[0],
            transformer_width=state["ln_final.weight"].shape[0],
            transformer_layers=count("transformer.resblocks."),
        )


# ---------------------------------------------------------------- image tower
def _conv_bn(cin: int, cout: int, k: int) -> tuple[nn.Conv2d, nn.BatchNorm2d]:
    return nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout)


class _Shortcut(nn.Module):
    """Average-pool then 1x1 conv + BN (CLIP's anti-aliased downsampling); children named ``0`` and ``1``."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.stride = stride
        self.add_module("0", nn.Conv2d(cin, cout, 1, bias=False))
        self.add_module("1", nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.stride > 1:
            x = F.avg_pool2d(x, self.stride)
        return self._modules["1"](self._modules["0"](x))


class _Bottleneck(nn.Module):
    """1x1 -> 3x3 -> (avg-pool when strided) -> 1x1 x4, with a residual; all convolutions have stride 1."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.stride = stride
        self.conv1, self.bn1 = _conv_bn(cin, planes, 1)
        self.conv2, self.bn2 = _conv_bn(planes, planes, 3)
        self.conv3, self.bn3 = _conv_bn(planes, planes * self.expansion, 1)
        needs_shortcut = stride > 1 or cin != planes * self.expansion
        self.downsample = _Shortcut(cin, planes * self.expansion, stride) if needs_shortcut else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        if self.stride > 1:
            out = F.avg_pool2d(out, self.stride)
        out = self.bn3(self.conv3(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


class _AttentionPool(nn.Module):
    """One query (the mean of the feature map) attends over the map plus itself: ``(N, C, H, W) -> (N, out)``."""

    def __init__(self, grid: int, dim: int, heads: int, out_dim: int) -> None:
        super().__init__()
        self.heads = heads
        self.positional_embedding = nn.Parameter(torch.randn(grid * grid + 1, dim) / dim ** 0.5)
        self.q_proj, self.k_proj, self.v_proj = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.c_proj = nn.Linear(dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c = x.shape[:2]
        x = x.flatten(2).transpose(1, 2)  # (N, HW, C)
        x = torch.cat([x.mean(1, keepdim=True), x], 1) + self.positional_embedding  # (N, 1+HW, C)
        def split(t):  # (N, L, C) -> (N, heads, L, C / heads)
            return t.unflatten(-1, (self.heads, c // self.heads)).transpose(1, 2)
        q, k, v = split(self.q_proj(x[:, :1])), split(self.k_proj(x)), split(self.v_proj(x))
        out = F.scaled_dot_product_attention(q, k, v)  # (N, heads, 1, C / heads)
        return self.c_proj(out.transpose(1, 2).reshape(n, c))


class _ModifiedResNet(nn.Module):
    """CLIP's ResNet: a 3-conv stem with an average pool, 4 bottleneck stages, attention pooling."""

    def __init__(self, cfg: LIVCLIPConfig) -> None:
        super().__init__()
        w = cfg.vision_width
        self.conv1 = nn.Conv2d(3, w // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(w // 2)
        self.conv2, self.bn2 = _conv_bn(w // 2, w // 2, 3)
        self.conv3, self.bn3 = _conv_bn(w // 2, w, 3)
        cin = w
        for i, blocks in enumerate(cfg.vision_layers):
            planes, stride = w * 2 ** i, 1 if i == 0 else 2
            stage = [_Bottleneck(cin, planes, stride)] + [_Bottleneck(planes * 4, planes) for _ in range(blocks - 1)]
            self.add_module(f"layer{i + 1}", nn.Sequential(*stage))
            cin = planes * 4
        self.attnpool = _AttentionPool(cfg.image_resolution // 32, w * 32, cfg.vision_heads, cfg.embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.avg_pool2d(F.relu(self.bn3(self.conv3(x))), 2)
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.attnpool(x)


# ---------------------------------------------------------------- text tower
class _CausalSelfAttention(nn.Module):
    """Multi-head self-attention with CLIP's parameter names (packed ``in_proj``, ``out_proj``)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.randn(3 * dim, dim) * dim ** -0.5)
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape  # (B, T, C)
        q, k, v = (s.unflatten(-1, (self.heads, c // self.heads)).transpose(1, 2)
                   for s in F.linear(x, self.in_proj_weight, self.in_proj_bias).chunk(3, -1))
        out = F.scaled_dot_product_attention(q, k, v, is_causal=True)  # (B, heads, T, C / heads)
        return self.out_proj(out.transpose(1, 2).reshape(b, t, c))


class _MLP(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.c_fc, self.c_proj = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.c_fc(x)
        return self.c_proj(h * torch.sigmoid(1.702 * h))  # CLIP's QuickGELU


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.ln_1, self.attn = nn.LayerNorm(dim), _CausalSelfAttention(dim, heads)
        self.ln_2, self.mlp = nn.LayerNorm(dim), _MLP(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class _Transformer(nn.Module):
    def __init__(self, dim: int, layers: int, heads: int) -> None:
        super().__init__()
        self.resblocks = nn.Sequential(*[_Block(dim, heads) for _ in range(layers)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.resblocks(x)


class LIVCLIP(nn.Module):
    """CLIP ResNet (image tower + text tower) with CLIP's state-dict layout, as LIV fine-tunes it.

    Args:
        config: the architecture (:meth:`LIVCLIPConfig.from_state_dict` for a checkpoint's).

    :meth:`encode_image` takes uint8 frames and applies LIV's preprocessing;
    :meth:`encode_text` takes token ids as ``clip.tokenize`` makes them. Neither
    normalises its output (LIV's ``sim`` does).

    Examples:
        >>> cfg = LIVCLIPConfig(embed_dim=32, image_resolution=64, vision_layers=(1, 1, 1, 1), vision_width=8,
        ...                     context_length=8, vocab_size=50, transformer_width=64, transformer_layers=1)
        >>> model = LIVCLIP(cfg).eval()
        >>> model.encode_image(torch.zeros(2, 3, 84, 84, dtype=torch.uint8)).shape
        torch.Size([2, 32])
    """

    def __init__(self, config: LIVCLIPConfig | None = None) -> None:
        super().__init__()
        cfg = self.config = config or LIVCLIPConfig()
        self.visual = _ModifiedResNet(cfg)
        self.transformer = _Transformer(cfg.transformer_width, cfg.transformer_layers, cfg.transformer_heads)
        self.token_embedding = nn.Embedding(cfg.vocab_size, cfg.transformer_width)
        self.positional_embedding = nn.Parameter(torch.randn(cfg.context_length, cfg.transformer_width) * 0.01)
        self.ln_final = nn.LayerNorm(cfg.transformer_width)
        tw = cfg.transformer_width
        self.text_projection = nn.Parameter(torch.randn(tw, cfg.embed_dim) * tw ** -0.5)
        self.logit_scale = nn.Parameter(torch.tensor(2.6592))  # log(1 / 0.07), CLIP's init; unused by LIV's reward
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(3, 1, 1), persistent=False)

    def preprocess(self, pixels: torch.Tensor) -> torch.Tensor:
        """uint8 ``[N, 3, H, W]`` -> normalised float ``[N, 3, R, R]``: LIV's Resize(R), CenterCrop(R), Normalize."""
        if pixels.dtype != torch.uint8:
            raise TypeError(f"LIVCLIP expects uint8 pixels, got {pixels.dtype}")
        r = self.config.image_resolution
        x = pixels.to(self.mean.dtype) / 255.0
        h, w = x.shape[-2:]
        if (h, w) != (r, r):
            # torchvision's Resize(int): the shorter side becomes r, the longer one keeps the aspect ratio.
            nh, nw = (r, int(r * w / h)) if h <= w else (int(r * h / w), r)
            x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=False)
            top, left = int(round((nh - r) / 2.0)), int(round((nw - r) / 2.0))
            x = x[..., top:top + r, left:left + r]
        return (x - self.mean) / self.std

    def encode_image(self, pixels: torch.Tensor) -> torch.Tensor:
        """uint8 frames ``[..., 3, H, W]`` -> image embeddings ``[..., embed_dim]``."""
        lead = pixels.shape[:-3]
        x = self.preprocess(pixels.reshape(-1, *pixels.shape[-3:]))
        return self.visual(x).reshape(*lead, -1)

    def encode_text(self, token_ids: torch.Tensor) -> torch.Tensor:
        """Token ids ``[B, context_length]`` (end-of-text the largest id, zero padding) -> ``[B, embed_dim]``."""
        x = self.token_embedding(token_ids) + self.positional_embedding  # (B, T, C)
        x = self.ln_final(self.transformer(x))
        eot = token_ids.argmax(-1)  # CLIP reads the features at the end-of-text token
        return x[torch.arange(x.shape[0]), eot] @ self.text_projection


def _bad_file(path: Path, what: str) -> ValueError:
    return ValueError(
        f"{path} is not a LIV checkpoint: {what}. Expected LIV's ResNet-50 checkpoint (the file `model.pt` that "
        f"liv.load_liv() puts in ~/.liv/resnet50/, or a LIV training run's snapshot.pt): a dict whose 'liv' entry is "
        f"the CLIP state dict, keys prefixed 'module.model.' or 'model.'.")


def load_liv_official(path: str | Path, *, map_location: str | torch.device = "cpu") -> LIVCLIP:
    """Load LIV's released (or fine-tuned) weights into :class:`LIVCLIP`, in eval mode, float32.

    Reads with ``torch.load(..., weights_only=True)`` (no arbitrary code runs);
    strips the ``module.`` (``DataParallel``) and ``model.`` prefixes; derives
    the architecture from the shapes; loads strictly, so every key is used.
    fp16 weights (LIV converts CLIP to half on GPUs) are cast to float32.

    Args:
        path: the checkpoint file.

    Keyword Args:
        map_location: passed to ``torch.load``. Defaults to ``"cpu"``.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a LIV checkpoint (says what is missing or unexpected).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"no LIV checkpoint at {path}: pass the path of LIV's resnet50 model.pt "
                                f"(see rlaif.reward.liv_official's docstring)")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError) as err:
        raise _bad_file(path, f"torch.load(weights_only=True) could not read it ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''})") from err
    if not isinstance(payload, dict) or "liv" not in payload:
        found = sorted(map(str, payload))[:8] if isinstance(payload, dict) else type(payload).__name__
        raise _bad_file(path, f"no 'liv' entry (found {found})")
    state = payload["liv"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise _bad_file(path, "its 'liv' entry is not a state dict of tensors")
    for prefix in ("module.", "model."):
        if state and all(k.startswith(prefix) for k in state):
            state = {k[len(prefix):]: v for k, v in state.items()}
    state = {k: v for k, v in state.items() if k not in _SCALARS}
    if "visual.proj" in state or "visual.class_embedding" in state:
        raise _bad_file(path, "it holds a CLIP ViT; LIV's released model, and this loader, are ResNet-50")
    missing = [k for k in _REQUIRED if k not in state]
    if missing:
        sample = sorted(state)[:5]
        raise _bad_file(path, f"missing CLIP keys {missing} (after removing the 'module.'/'model.' prefixes the "
                              f"keys start {sample})")
    try:
        model = LIVCLIP(LIVCLIPConfig.from_state_dict(state))
        result = model.load_state_dict(state, strict=False)
    except (RuntimeError, ValueError, KeyError, IndexError) as err:  # shapes that don't fit CLIP's layout
        raise _bad_file(path, f"its tensors don't fit CLIP's ResNet layout ({str(err).splitlines()[0]}...)") from err
    if result.missing_keys or result.unexpected_keys:
        raise _bad_file(path, f"its keys don't form CLIP's ResNet layout: missing {result.missing_keys[:5]}, "
                              f"unexpected {result.unexpected_keys[:5]}")
    return model.eval()


def _load_tokenizer(tokenizer):
    if isinstance(tokenizer, (str, Path)):
        try:
            from transformers import CLIPTokenizer
        except ImportError as err:  # pragma: no cover - transformers is a dependency of the critic
            raise ImportError("a tokenizer directory needs `transformers` (pip install transformers)") from err
        directory = Path(tokenizer).expanduser()
        if not directory.is_dir():
            raise FileNotFoundError(f"{directory} is not a directory holding a transformers CLIPTokenizer "
                                    f"(vocab.json + merges.txt, or tokenizer.json)")
        return CLIPTokenizer.from_pretrained(str(directory))
    return tokenizer


def tokenize(texts: Sequence[str], tokenizer, *, context_length: int = 77) -> torch.Tensor:
    """Token ids ``[B, context_length]`` laid out as ``clip.tokenize`` does (start, text, end, zero padding).

    Args:
        texts: the strings.
        tokenizer: a local directory of a transformers ``CLIPTokenizer`` (loaded with
            ``CLIPTokenizer.from_pretrained(directory)``; nothing is downloaded), or a
            tokenizer object returning ``{"input_ids": [[...], ...]}`` with start and end tokens.
    """
    tok = _load_tokenizer(tokenizer)
    ids = tok(list(texts))["input_ids"]
    out = torch.zeros(len(ids), context_length, dtype=torch.long)
    for i, row in enumerate(ids):
        if len(row) > context_length:
            raise ValueError(f"text {texts[i]!r} is {len(row)} tokens, more than the context length {context_length}")
        out[i, :len(row)] = torch.as_tensor(row)
    return out


class OfficialLIVReward(TensorDictModuleBase):
    """LIV's reward with the official weights: ``cos(phi(pixels), goal)``; reads ``pixels``, writes ``reward``.

    The same interface as :class:`~rlaif.reward.liv.LIVReward`, usable in
    :class:`~rlaif.reward.RewardModelTransform`. Build it from goal frames
    (:meth:`from_goal_frames`: the normalised mean of their embeddings) or goal
    text (:meth:`from_text`: token ids, or text and a local ``CLIPTokenizer``
    directory), or straight from a checkpoint file (:meth:`from_checkpoint`).

    Args:
        model: the loaded CLIP (:func:`load_liv_official`).
        goal: the goal embedding ``[embed_dim]`` (normalised here).

    Keyword Args:
        in_key, out_key: TensorDict keys. Defaults to ``"pixels"`` and ``"reward"``.

    Examples:
        >>> cfg = LIVCLIPConfig(embed_dim=32, image_resolution=64, vision_layers=(1, 1, 1, 1), vision_width=8,
        ...                     context_length=8, vocab_size=50, transformer_width=64, transformer_layers=1)
        >>> model = LIVCLIP(cfg).eval()  # in practice: load_liv_official(path)
        >>> goal = torch.full((1, 3, 64, 64), 200, dtype=torch.uint8)
        >>> reward = OfficialLIVReward.from_goal_frames(model, goal)
        >>> from tensordict import TensorDict
        >>> reward(TensorDict({"pixels": goal.expand(4, 3, 64, 64)}, [4]))["reward"].shape
        torch.Size([4, 1])
    """

    def __init__(self, model: LIVCLIP, goal: torch.Tensor, *, in_key="pixels", out_key="reward") -> None:
        super().__init__()
        self.model = model.eval()
        self.register_buffer("goal", F.normalize(goal.detach().reshape(-1).to(torch.float32), dim=0))
        self.in_keys, self.out_keys = [in_key], [out_key]

    @classmethod
    def from_goal_frames(cls, model: LIVCLIP, frames: torch.Tensor, **kw) -> "OfficialLIVReward":
        """Image goal: uint8 ``[K, 3, H, W]`` frames (e.g. successful episodes' last frames)."""
        with torch.no_grad():
            return cls(model, F.normalize(model.encode_image(frames), dim=-1).mean(0), **kw)

    @classmethod
    def from_text(cls, model: LIVCLIP, goal_text: str | None = None, *, tokenizer=None,
                  token_ids: torch.Tensor | None = None, **kw) -> "OfficialLIVReward":
        """Language goal: ``token_ids`` (``[L]`` or ``[1, L]``, e.g. ``clip.tokenize([text])``) or ``goal_text``
        with ``tokenizer`` (a local ``CLIPTokenizer`` directory; see :func:`tokenize`)."""
        if token_ids is None:
            if goal_text is None or tokenizer is None:
                raise ValueError("from_text needs token_ids, or goal_text and a tokenizer (a local CLIPTokenizer "
                                 "directory): CLIP's vocabulary is not bundled, nothing is downloaded")
            token_ids = tokenize([goal_text], tokenizer, context_length=model.config.context_length)
        token_ids = torch.as_tensor(token_ids, dtype=torch.long).reshape(1, -1)
        if token_ids.shape[1] != model.config.context_length:
            raise ValueError(f"token_ids have {token_ids.shape[1]} positions; this model's context is "
                             f"{model.config.context_length}")
        with torch.no_grad():
            return cls(model, model.encode_text(token_ids)[0], **kw)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, goal_text: str | None = None, goal_frames: torch.Tensor | None = None,
                        tokenizer=None, token_ids: torch.Tensor | None = None,
                        map_location: str | torch.device = "cpu", **kw) -> "OfficialLIVReward":
        """:func:`load_liv_official` then :meth:`from_goal_frames` (``goal_frames``) or :meth:`from_text`."""
        model = load_liv_official(path, map_location=map_location)
        if goal_frames is not None:
            return cls.from_goal_frames(model, goal_frames, **kw)
        return cls.from_text(model, goal_text, tokenizer=tokenizer, token_ids=token_ids, **kw)

    @torch.no_grad()
    def rewards(self, pixels: torch.Tensor) -> torch.Tensor:
        """``[..., 3, H, W]`` -> ``[...]`` cosine similarity to the goal (LIV's ``sim``)."""
        return F.normalize(self.model.encode_image(pixels), dim=-1) @ self.goal

    def predict(self, pixels: torch.Tensor) -> torch.Tensor:
        """``[N, 3, H, W]`` -> ``[N, 1]`` (the tensor path :class:`~rlaif.reward.RewardModelTransform` uses)."""
        return self.rewards(pixels).unsqueeze(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.rewards(tensordict.get(self.in_keys[0])).unsqueeze(-1))
        return tensordict
