"""LLaVA-1.5 checkpoints in Hugging Face format (``llava-hf/llava-1.5-7b-hf`` layout) as CriticGPT backbones.

This is the paper's setting: CLIP ViT-L/14-336 (frozen), LLaVA's trained
``multi_modal_projector`` (fine-tuned further), Vicuna (frozen, with LoRA on its
attention and MLP projections). Everything is loaded with transformers' own
classes from a local directory; nothing is downloaded. The same directory with
no adapter is the zero-shot LLaVA-1.5 row of Table 1.

Example (GPU, real weights in ``/models/llava-1.5-7b-hf``)::

    critic = load_llava_critic("/models/llava-1.5-7b-hf", dtype=torch.float16, device="cuda")
"""

from __future__ import annotations

from pathlib import Path

import torch

from rlaif.critic.lora import LoRAConfig
from rlaif.critic.model import CLIPVisionTower, CriticGPT, VideoProjector

__all__ = ["load_llava_critic", "check_llava_dir"]


def check_llava_dir(path: str | Path) -> Path:
    """Fail early, with what to do, when ``path`` is not a LLaVA checkpoint directory."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"LLaVA weights directory {path} does not exist; download llava-hf/llava-1.5-7b-hf "
                                "(e.g. `hf download llava-hf/llava-1.5-7b-hf --local-dir DIR`) on a "
                                "machine with network access and pass DIR")
    config = path / "config.json"
    if not config.exists():
        raise FileNotFoundError(f"{path} has no config.json: not a Hugging Face checkpoint directory")
    import json

    model_type = json.loads(config.read_text()).get("model_type")
    if model_type != "llava":
        raise ValueError(f"{config} has model_type {model_type!r}; expected 'llava' (the llava-hf format). "
                         "Original haotian-liu/LLaVA checkpoints must be converted with transformers' "
                         "convert_llava_weights_to_hf.py first")
    if not any(path.glob("*.safetensors")) and not any(path.glob("*.bin")):
        raise FileNotFoundError(f"{path} has a config but no weight files (*.safetensors)")
    return path


def load_llava_critic(path: str | Path, *, lora: LoRAConfig | None = LoRAConfig(), tokens_per_frame: int = 16,
                      max_frames: int = 16, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
                      seed: int = 0) -> CriticGPT:
    """A :class:`CriticGPT` on a local ``llava-hf`` checkpoint (``lora=None``: zero-shot, no adapters).

    Each frame's 24x24 CLIP patch grid is average-pooled to ``tokens_per_frame``
    tokens before LLaVA's projector, so 2 x K frames fit Vicuna's 4K context.
    Zero-shot, the trajectory markers and frame positions are zero (LLaVA as it is).
    """
    from transformers import AutoTokenizer, LlavaForConditionalGeneration

    path = check_llava_dir(path)
    model = LlavaForConditionalGeneration.from_pretrained(path, dtype=dtype).to(device)
    tokenizer = AutoTokenizer.from_pretrained(path)
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.unk_token or tokenizer.eos_token
    layer = model.config.vision_feature_layer
    if not isinstance(layer, int):
        raise ValueError(f"vision_feature_layer {layer!r}: only a single layer is supported")
    if model.config.vision_feature_select_strategy != "default":
        raise ValueError("only vision_feature_select_strategy='default' (drop CLS) is supported")
    vision = CLIPVisionTower(model.model.vision_tower, feature_layer=layer)
    lm_dim = model.config.text_config.hidden_size
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        emb_std = float(model.get_input_embeddings().weight.detach().float().std())
        # The projector trains in float32 (its output is cast to the LM's dtype at the splice).
        projector = VideoProjector(model.model.multi_modal_projector.float(), lm_dim,
                                   tokens_per_frame=tokens_per_frame, max_frames=max_frames,
                                   init_std=0.0 if lora is None else emb_std).to(device)
        return CriticGPT(vision, projector, model, tokenizer, lora_root=model.model.language_model, lora=lora,
                         name=f"criticgpt-llava:{path.name}" if lora is not None else f"llava:{path.name}")
