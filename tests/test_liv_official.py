"""The official-LIV loader, on checkpoints the tests write with LIV's key layout (tiny widths)."""

import string

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rlaif.envs import make_metaworld_env
from rlaif.reward import (
    LIVCLIP,
    LIVCLIPConfig,
    OfficialLIVReward,
    RewardModelTransform,
    load_liv_official,
)
from rlaif.reward.liv_official import tokenize

TINY = dict(embed_dim=32, image_resolution=64, vision_layers=(1, 2, 1, 1), vision_width=8, context_length=12,
            vocab_size=60, transformer_width=64, transformer_layers=2)


def _official_shapes(embed_dim, image_resolution, vision_layers, vision_width, context_length, vocab_size,
                     transformer_width, transformer_layers):
    """Names and shapes of OpenAI CLIP's ResNet state dict (clip/model.py: ModifiedResNet, Transformer, CLIP)."""
    s, w = {}, vision_width

    def bn(prefix, c):
        s.update({f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                  f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()})

    s["visual.conv1.weight"] = (w // 2, 3, 3, 3); bn("visual.bn1", w // 2)  # noqa: E702
    s["visual.conv2.weight"] = (w // 2, w // 2, 3, 3); bn("visual.bn2", w // 2)  # noqa: E702
    s["visual.conv3.weight"] = (w, w // 2, 3, 3); bn("visual.bn3", w)  # noqa: E702
    inplanes = w
    for i, blocks in enumerate(vision_layers):
        planes = w * 2 ** i
        for b in range(blocks):
            p = f"visual.layer{i + 1}.{b}"
            s[f"{p}.conv1.weight"] = (planes, inplanes, 1, 1); bn(f"{p}.bn1", planes)  # noqa: E702
            s[f"{p}.conv2.weight"] = (planes, planes, 3, 3); bn(f"{p}.bn2", planes)  # noqa: E702
            s[f"{p}.conv3.weight"] = (planes * 4, planes, 1, 1); bn(f"{p}.bn3", planes * 4)  # noqa: E702
            if b == 0 and (i > 0 or inplanes != planes * 4):
                s[f"{p}.downsample.0.weight"] = (planes * 4, inplanes, 1, 1)
                bn(f"{p}.downsample.1", planes * 4)
            inplanes = planes * 4
    d = w * 32
    s["visual.attnpool.positional_embedding"] = ((image_resolution // 32) ** 2 + 1, d)
    for n in ("q", "k", "v"):
        s[f"visual.attnpool.{n}_proj.weight"], s[f"visual.attnpool.{n}_proj.bias"] = (d, d), (d,)
    s["visual.attnpool.c_proj.weight"], s["visual.attnpool.c_proj.bias"] = (embed_dim, d), (embed_dim,)
    tw = transformer_width
    for layer in range(transformer_layers):
        p = f"transformer.resblocks.{layer}"
        s.update({f"{p}.attn.in_proj_weight": (3 * tw, tw), f"{p}.attn.in_proj_bias": (3 * tw,),
                  f"{p}.attn.out_proj.weight": (tw, tw), f"{p}.attn.out_proj.bias": (tw,),
                  f"{p}.ln_1.weight": (tw,), f"{p}.ln_1.bias": (tw,),
                  f"{p}.mlp.c_fc.weight": (4 * tw, tw), f"{p}.mlp.c_fc.bias": (4 * tw,),
                  f"{p}.mlp.c_proj.weight": (tw, 4 * tw), f"{p}.mlp.c_proj.bias": (tw,),
                  f"{p}.ln_2.weight": (tw,), f"{p}.ln_2.bias": (tw,)})
    s.update({"positional_embedding": (context_length, tw), "text_projection": (tw, embed_dim), "logit_scale": (),
              "token_embedding.weight": (vocab_size, tw), "ln_final.weight": (tw,), "ln_final.bias": (tw,)})
    return s


def _random_state(seed=0, **cfg):
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, shape in _official_shapes(**cfg).items():
        if k.endswith("num_batches_tracked"):
            state[k] = torch.tensor(7)
        elif k.endswith("running_var"):
            state[k] = torch.rand(shape, generator=g) + 0.5  # BN statistics that matter in eval mode
        else:
            state[k] = torch.randn(shape, generator=g) * 0.2
    return state


@pytest.fixture
def checkpoint(tmp_path):
    state = _random_state(**TINY)
    path = tmp_path / "model.pt"
    torch.save({"liv": {f"module.model.{k}": v for k, v in state.items()}}, path)  # liv.load_liv's layout
    return path, state


def test_layout_matches_clip_rn50_and_the_config_is_read_from_shapes():
    rn50 = dict(embed_dim=1024, image_resolution=224, vision_layers=(3, 4, 6, 3), vision_width=64,
                context_length=77, vocab_size=49408, transformer_width=512, transformer_layers=12)
    shapes = _official_shapes(**rn50)
    meta = {k: torch.empty(v, device="meta") for k, v in shapes.items()}
    cfg = LIVCLIPConfig.from_state_dict(meta)
    assert cfg == LIVCLIPConfig(**rn50) == LIVCLIPConfig()  # the defaults are RN50
    assert (cfg.vision_heads, cfg.transformer_heads) == (32, 8)
    with torch.device("meta"):
        ours = {k: tuple(v.shape) for k, v in LIVCLIP(cfg).state_dict().items()}
    assert ours == shapes


def test_load_consumes_every_key(checkpoint):
    path, state = checkpoint
    model = load_liv_official(path)
    assert not model.training and model.config == LIVCLIPConfig(**TINY)
    loaded = model.state_dict()
    assert loaded.keys() == state.keys()
    assert all(torch.equal(loaded[k], state[k]) for k in state)


def test_loads_a_training_snapshot_in_half_precision(tmp_path, checkpoint):
    _, state = checkpoint  # LIV's trainer saves model.module.state_dict() ('model.' keys), optimizer, step
    snap = {"liv": {f"model.{k}": (v.half() if v.is_floating_point() else v) for k, v in state.items()},
            "optimizer": {"state": {}, "param_groups": [{"lr": 1e-5, "params": [0, 1]}]}, "global_step": 12}
    torch.save(snap, tmp_path / "snapshot.pt")
    model = load_liv_official(tmp_path / "snapshot.pt")
    w = model.visual.conv1.weight
    assert w.dtype == torch.float32 and torch.equal(w, state["visual.conv1.weight"].half().float())


def _reference_image_embedding(state, pixels):
    """CLIP's image tower written out with torch's reference ops (F.multi_head_attention_forward, as CLIP does)."""
    x = F.interpolate(pixels.float() / 255, size=(64, 64), mode="bilinear", align_corners=False)
    mean, std = torch.tensor([0.48145466, 0.4578275, 0.40821073]), torch.tensor([0.26862954, 0.26130258, 0.27577711])
    x = (x - mean[:, None, None]) / std[:, None, None]

    def bn(x, p):
        return F.batch_norm(x, state[f"{p}.running_mean"], state[f"{p}.running_var"], state[f"{p}.weight"],
                            state[f"{p}.bias"], training=False)

    x = F.relu(bn(F.conv2d(x, state["visual.conv1.weight"], stride=2, padding=1), "visual.bn1"))
    x = F.relu(bn(F.conv2d(x, state["visual.conv2.weight"], padding=1), "visual.bn2"))
    x = F.avg_pool2d(F.relu(bn(F.conv2d(x, state["visual.conv3.weight"], padding=1), "visual.bn3")), 2)
    for i, blocks in enumerate(TINY["vision_layers"]):
        for b in range(blocks):
            p, stride = f"visual.layer{i + 1}.{b}", 2 if (i > 0 and b == 0) else 1
            out = F.relu(bn(F.conv2d(x, state[f"{p}.conv1.weight"]), f"{p}.bn1"))
            out = F.relu(bn(F.conv2d(out, state[f"{p}.conv2.weight"], padding=1), f"{p}.bn2"))
            out = F.avg_pool2d(out, stride) if stride > 1 else out
            out = bn(F.conv2d(out, state[f"{p}.conv3.weight"]), f"{p}.bn3")
            if f"{p}.downsample.0.weight" in state:
                sc = F.avg_pool2d(x, stride) if stride > 1 else x
                x = bn(F.conv2d(sc, state[f"{p}.downsample.0.weight"]), f"{p}.downsample.1")
            x = F.relu(out + x)
    a = "visual.attnpool"
    t = x.flatten(2).permute(2, 0, 1)
    t = torch.cat([t.mean(0, keepdim=True), t]) + state[f"{a}.positional_embedding"][:, None]
    out, _ = F.multi_head_attention_forward(
        t[:1], t, t, t.shape[-1], TINY["vision_width"] * 32 // 64, None,
        torch.cat([state[f"{a}.{n}_proj.bias"] for n in "qkv"]), None, None, False, 0.0,
        state[f"{a}.c_proj.weight"], state[f"{a}.c_proj.bias"], training=False, need_weights=False,
        use_separate_proj_weight=True, q_proj_weight=state[f"{a}.q_proj.weight"],
        k_proj_weight=state[f"{a}.k_proj.weight"], v_proj_weight=state[f"{a}.v_proj.weight"])
    return out[0]


def _reference_text_embedding(state, ids):
    """CLIP's text tower with torch's nn.MultiheadAttention and CLIP's additive -inf causal mask."""
    tw, n = TINY["transformer_width"], TINY["context_length"]
    x = (state["token_embedding.weight"][ids] + state["positional_embedding"]).transpose(0, 1)  # (L, B, C)
    mask = torch.full((n, n), float("-inf")).triu_(1)
    for layer in range(TINY["transformer_layers"]):
        p = f"transformer.resblocks.{layer}"
        mha = torch.nn.MultiheadAttention(tw, tw // 64)
        mha.load_state_dict({k[len(f"{p}.attn."):]: v for k, v in state.items() if k.startswith(f"{p}.attn.")})
        h = F.layer_norm(x, (tw,), state[f"{p}.ln_1.weight"], state[f"{p}.ln_1.bias"])
        x = x + mha(h, h, h, need_weights=False, attn_mask=mask)[0]
        h = F.linear(F.layer_norm(x, (tw,), state[f"{p}.ln_2.weight"], state[f"{p}.ln_2.bias"]),
                     state[f"{p}.mlp.c_fc.weight"], state[f"{p}.mlp.c_fc.bias"])
        x = x + F.linear(h * torch.sigmoid(1.702 * h), state[f"{p}.mlp.c_proj.weight"], state[f"{p}.mlp.c_proj.bias"])
    x = F.layer_norm(x.transpose(0, 1), (tw,), state["ln_final.weight"], state["ln_final.bias"])
    return x[torch.arange(x.shape[0]), ids.argmax(-1)] @ state["text_projection"]


def test_reward_equals_a_direct_computation(checkpoint):
    path, state = checkpoint
    model = load_liv_official(path)
    frames = torch.randint(0, 256, (5, 3, 84, 84), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ref = _reference_image_embedding(state, frames)
        assert torch.allclose(model.encode_image(frames), ref, atol=1e-4, rtol=1e-4)

        goal = OfficialLIVReward.from_goal_frames(model, frames[-2:])
        g = F.normalize(F.normalize(ref[-2:], dim=-1).mean(0), dim=0)
        assert torch.allclose(goal.rewards(frames), F.cosine_similarity(ref, g[None], dim=-1), atol=1e-5)

        ids = torch.zeros(1, TINY["context_length"], dtype=torch.long)
        ids[0, :5] = torch.tensor([TINY["vocab_size"] - 2, 3, 17, 9, TINY["vocab_size"] - 1])  # sot ... eot
        text = OfficialLIVReward.from_text(model, token_ids=ids)
        t = _reference_text_embedding(state, ids)[0]
        assert torch.allclose(text.rewards(frames), F.cosine_similarity(ref, t[None], dim=-1), atol=1e-5)


def test_output_spec_shape_and_dtype(checkpoint):
    model = load_liv_official(checkpoint[0])
    frames = torch.randint(0, 256, (2, 4, 3, 64, 64), dtype=torch.uint8)
    reward = OfficialLIVReward.from_goal_frames(model, frames[0, -1:], out_key="liv")
    td = reward(TensorDict({"pixels": frames}, [2, 4]))
    assert td["liv"].shape == (2, 4, 1) and td["liv"].dtype == torch.float32
    assert td["liv"].abs().max() <= 1 + 1e-5 and not td["liv"].requires_grad
    assert torch.allclose(reward.predict(frames[0]), td["liv"][0])
    assert torch.allclose(td["liv"][0, -1], torch.ones(1), atol=1e-5)  # the goal frame itself: cos = 1


def test_text_goal_with_a_local_clip_tokenizer(tmp_path, checkpoint):
    from transformers import CLIPTokenizer

    letters = string.ascii_lowercase  # a toy BPE vocabulary: letters, word-final letters, specials last (CLIP's order)
    vocab = {c: i for i, c in enumerate(letters)} | {c + "</w>": 26 + i for i, c in enumerate(letters)}
    vocab |= {"<|startoftext|>": 58, "<|endoftext|>": 59}
    CLIPTokenizer(vocab=vocab, merges=[]).save_pretrained(tmp_path / "tok")
    ids = tokenize(["reach"], tmp_path / "tok", context_length=TINY["context_length"])
    expected = [58, 17, 4, 0, 2, 26 + 7, 59] + [0] * (TINY["context_length"] - 7)  # r e a c h</w>
    assert ids.tolist() == [expected]
    model = load_liv_official(checkpoint[0])
    a = OfficialLIVReward.from_text(model, "reach", tokenizer=str(tmp_path / "tok"))
    b = OfficialLIVReward.from_text(model, token_ids=torch.tensor(expected))
    assert torch.allclose(a.goal, b.goal)
    with pytest.raises(ValueError, match="tokenizer"):
        OfficialLIVReward.from_text(model, "reach")
    with pytest.raises(ValueError, match="more than the context length"):
        tokenize(["reach " * 10], tmp_path / "tok", context_length=TINY["context_length"])


def test_bad_files_give_a_clear_error(tmp_path, checkpoint):
    _, state = checkpoint
    with pytest.raises(FileNotFoundError, match="no LIV checkpoint"):
        load_liv_official(tmp_path / "absent.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="not a LIV checkpoint.*could not read"):
        load_liv_official(tmp_path / "junk.pt")
    torch.save({"state_dict": state}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"no 'liv' entry \(found \['state_dict'\]\)"):
        load_liv_official(tmp_path / "other.pt")
    torch.save({"liv": {f"module.model.{k}": v for k, v in state.items() if k != "text_projection"}},
               tmp_path / "partial.pt")
    with pytest.raises(ValueError, match=r"missing CLIP keys \['text_projection'\]"):
        load_liv_official(tmp_path / "partial.pt")
    extra = dict(state, **{"visual.layer1.0.extra.weight": torch.zeros(3)})
    torch.save({"liv": extra}, tmp_path / "extra.pt")
    with pytest.raises(ValueError, match=r"unexpected \['visual.layer1.0.extra.weight'\]"):
        load_liv_official(tmp_path / "extra.pt")
    torch.save({"liv": dict(state, **{"visual.proj": torch.zeros(4, 4)})}, tmp_path / "vit.pt")
    with pytest.raises(ValueError, match="ViT"):
        load_liv_official(tmp_path / "vit.pt")


def test_transform_round_trip_on_metaworld(checkpoint):
    model = load_liv_official(checkpoint[0])
    goal = torch.full((1, 3, 64, 64), 128, dtype=torch.uint8)
    reward = OfficialLIVReward.from_goal_frames(model, goal)
    env = TransformedEnv(make_metaworld_env("reach", from_pixels=True, image_size=64, seed=0),
                         RewardModelTransform(reward))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "reward"].shape == (3, 1) and td["next", "reward"].dtype == torch.float32
    assert torch.allclose(td["next", "reward"], reward.predict(td["next", "pixels"]), atol=1e-6)
    assert td["next", "env_reward"].shape == (3, 1)
