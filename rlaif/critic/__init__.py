"""CriticGPT: a LLaVA-style video critic (frozen vision encoder -> trained projector -> LM with LoRA)."""

from rlaif.critic.compact import (
    CompactConfig,
    CompactVisionEncoder,
    build_compact_lm,
    load_compact_critic,
    pretrain_lm,
    pretrain_vision,
    save_compact_backbone,
    train_tokenizer,
    vision_targets,
)
from rlaif.critic.llava import check_llava_dir, load_llava_critic
from rlaif.critic.lora import (
    LoRAConfig,
    LoRALinear,
    apply_lora,
    load_lora_state_dict,
    lora_state_dict,
    merge_lora,
    parameter_report,
    unmerge_lora,
)
from rlaif.critic.model import CLIPVisionTower, CriticGPT, VideoProjector, mlp2x_gelu
from rlaif.critic.splice import IGNORE_INDEX, VIDEO_TOKEN_INDEX, ChatFormat, splice_video, tokenize_example, tokenize_prompt

__all__ = [
    "CompactConfig", "CompactVisionEncoder", "build_compact_lm", "load_compact_critic", "pretrain_lm",
    "pretrain_vision", "save_compact_backbone", "train_tokenizer", "vision_targets",
    "check_llava_dir", "load_llava_critic",
    "LoRAConfig", "LoRALinear", "apply_lora", "load_lora_state_dict", "lora_state_dict", "merge_lora",
    "parameter_report", "unmerge_lora",
    "CLIPVisionTower", "CriticGPT", "VideoProjector", "mlp2x_gelu",
    "IGNORE_INDEX", "VIDEO_TOKEN_INDEX", "ChatFormat", "splice_video", "tokenize_example", "tokenize_prompt",
]
