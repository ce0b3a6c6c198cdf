"""CriticGPT components: LoRA, the video splice and label masking, the HF LLaVA round trip, compact backbones."""

import json

import pytest
import torch
from torch import nn

from rlaif.critic import (
    IGNORE_INDEX, VIDEO_TOKEN_INDEX, CompactVisionEncoder, LoRAConfig, LoRALinear, apply_lora, build_compact_lm,
    check_llava_dir, load_compact_critic, load_llava_critic, load_lora_state_dict, lora_state_dict, merge_lora,
    save_compact_backbone, splice_video, tokenize_example, train_tokenizer, unmerge_lora,
)
from rlaif.critic.compact import CompactConfig
from rlaif.critic.splice import to_left_padding

TEXTS = [
    "A chat between a curious human and an artificial intelligence assistant. USER: Two robot trajectories try to "
    "press a button. Which is better? ASSISTANT: Trajectory 1 completes the task at step 40. Answer: 1",
    "USER: The robot should open a drawer. ASSISTANT: Neither completes the task. Answer: 2",
] * 10


@pytest.fixture(scope="module")
def tokenizer():
    return train_tokenizer(TEXTS, vocab_size=320)


def _tiny_llava(tokenizer, path):
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig, LlavaForConditionalGeneration

    torch.manual_seed(0)
    vc = CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                          image_size=32, patch_size=8, projection_dim=32)
    tc = LlamaConfig(vocab_size=len(tokenizer), hidden_size=48, intermediate_size=96, num_hidden_layers=2,
                     num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=512,
                     bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                     pad_token_id=tokenizer.pad_token_id)
    config = LlavaConfig(vision_config=vc, text_config=tc, image_token_index=len(tokenizer) - 1,
                         projector_hidden_act="gelu", vision_feature_layer=-2, vision_feature_select_strategy="default")
    model = LlavaForConditionalGeneration(config)
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    return model


@pytest.fixture(scope="module")
def llava_dir(tokenizer, tmp_path_factory):
    path = tmp_path_factory.mktemp("llava") / "tiny-llava-hf"
    _tiny_llava(tokenizer, path)
    return path


# ---------------------------------------------------------------- LoRA
def test_lora_is_identity_at_init_and_merge_equals_unmerged():
    torch.manual_seed(0)
    base = nn.Sequential(nn.Linear(8, 16), nn.ReLU(), nn.Linear(16, 4))
    x = torch.randn(5, 8)
    ref = base(x)
    names = apply_lora(base, LoRAConfig(rank=2, alpha=4.0, dropout=0.0, target=r"^(0|2)$"))
    assert names == ["0", "2"] and isinstance(base[0], LoRALinear)
    assert torch.equal(base(x), ref)  # B = 0
    with torch.no_grad():
        for m in (base[0], base[2]):
            m.lora_B.normal_()
    y = base(x)
    assert not torch.allclose(y, ref)
    merge_lora(base)
    assert torch.allclose(base(x), y, atol=1e-5)
    unmerge_lora(base)
    assert torch.allclose(base(x), y, atol=1e-6)
    assert not base[0].base.weight.requires_grad and base[0].lora_A.requires_grad


def test_lora_trains_only_adapters_and_state_round_trips():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(8, 8), nn.Linear(8, 2))
    apply_lora(model, LoRAConfig(rank=2, target=r"^0$"))
    model(torch.randn(3, 8)).sum().backward()
    with_grad = sorted(n for n, p in model.named_parameters() if p.grad is not None)
    assert with_grad == ["0.lora_A", "0.lora_B"]
    state = lora_state_dict(model)
    assert set(state) == {"0.lora_A", "0.lora_B"}
    other = nn.Sequential(nn.Linear(8, 8), nn.Linear(8, 2))
    other.load_state_dict({k.replace(".base", ""): v for k, v in model.state_dict().items() if "lora" not in k})
    apply_lora(other, LoRAConfig(rank=2, target=r"^0$"))
    with torch.no_grad():
        model[0].lora_B.fill_(0.3)
    load_lora_state_dict(other, lora_state_dict(model))
    x = torch.randn(4, 8)
    other.eval(), model.eval()  # no adapter dropout
    assert torch.allclose(other(x), model(x))
    with pytest.raises(KeyError, match="another LoRA target"):
        load_lora_state_dict(other, {"0.lora_A": state["0.lora_A"]})
    with pytest.raises(ValueError, match="matches no nn.Linear"):
        apply_lora(nn.Sequential(nn.Linear(2, 2)), LoRAConfig(target="q_proj"))


# -------------------------------------------------------- splice, masks
def test_splice_places_video_at_each_rows_placeholder():
    d = 3
    ids = torch.tensor([[5, VIDEO_TOKEN_INDEX, 6, 0], [7, 8, VIDEO_TOKEN_INDEX, 9]])
    mask = torch.tensor([[1, 1, 1, 0], [1, 1, 1, 1]])
    labels = torch.tensor([[IGNORE_INDEX, IGNORE_INDEX, 6, IGNORE_INDEX], [IGNORE_INDEX, IGNORE_INDEX, IGNORE_INDEX, 9]])
    text = ids.clamp(min=0).float()[..., None].expand(-1, -1, d)  # embedding = the token id
    video = -torch.arange(1, 5).float().reshape(2, 2, 1).expand(-1, -1, d)  # row 0: -1,-2 ; row 1: -3,-4
    emb, m, lab = splice_video(text, ids, mask, video, labels)
    assert emb[..., 0].tolist() == [[5, -1, -2, 6, 0], [7, 8, -3, -4, 9]]
    assert m.tolist() == [[1, 1, 1, 1, 0], [1, 1, 1, 1, 1]]
    assert lab.tolist() == [[-100, -100, -100, 6, -100], [-100, -100, -100, -100, 9]]
    left, lm = to_left_padding(emb, m)
    assert left[..., 0].tolist() == [[0, 5, -1, -2, 6], [7, 8, -3, -4, 9]] and lm.tolist()[0] == [0, 1, 1, 1, 1]
    with pytest.raises(ValueError, match="exactly one video placeholder"):
        splice_video(text, torch.tensor([[5, 6, 7, 0], [7, 8, VIDEO_TOKEN_INDEX, 9]]), mask, video)


def test_labels_cover_the_answer_only(tokenizer):
    ids, labels = tokenize_example(tokenizer, "<video>\nWhich trajectory is better?", "Trajectory 1. Answer: 1")
    assert ids[0] == tokenizer.bos_token_id and ids.count(VIDEO_TOKEN_INDEX) == 1
    answer = [t for t, lab in zip(ids, labels) if lab != IGNORE_INDEX]
    assert answer[-1] == tokenizer.eos_token_id
    assert tokenizer.decode(answer[:-1]).strip() == "Trajectory 1. Answer: 1"
    assert all(lab == IGNORE_INDEX for lab in labels[: ids.index(VIDEO_TOKEN_INDEX) + 1])
    with pytest.raises(ValueError, match="exactly once"):
        tokenize_example(tokenizer, "no placeholder", "x")
    with pytest.raises(ValueError, match="exceeds max_length"):
        tokenize_example(tokenizer, "<video> q", "a " * 50, max_length=10)


# ------------------------------------------------------ HF LLaVA path
def test_llava_checkpoint_round_trip_and_zero_shot(tokenizer, llava_dir):
    from transformers import LlavaForConditionalGeneration

    saved = LlavaForConditionalGeneration.from_pretrained(llava_dir)
    critic = load_llava_critic(llava_dir, lora=None, tokens_per_frame=4)
    ref = saved.state_dict()
    for k, v in critic.lm.state_dict().items():
        assert torch.equal(v, ref[k]), k  # every weight came back from disk
    assert critic.projector.projector is critic.lm.model.multi_modal_projector  # LLaVA's own projector
    frames = torch.randint(0, 256, (3, 2, 3, 3, 32, 32), dtype=torch.uint8)
    prompts = ["<video>\nWhich is better?", "Compare the two trajectories of the robot\n<video>", "x <video> y"]
    batched = critic.generate(prompts, frames=frames, max_new_tokens=6)
    single = [critic.generate([p], frames=frames[i:i + 1], max_new_tokens=6)[0] for i, p in enumerate(prompts)]
    assert batched == single and all(isinstance(s, str) for s in batched)  # left padding changes nothing


def test_llava_lora_grads_reach_only_adapters_and_projector(llava_dir):
    critic = load_llava_critic(llava_dir, lora=LoRAConfig(rank=4), tokens_per_frame=4)
    assert critic.lora_names and all("vision_tower" not in n for n in critic.lora_names)
    frames = torch.randint(0, 256, (2, 2, 3, 3, 32, 32), dtype=torch.uint8)
    enc = critic.tokenize(["<video>\nWhich is better?", "Compare them <video>"], ["Answer: 1", "Answer: 2"])
    total, count = critic(**enc, features=critic.encode_frames(frames))
    assert int(count) == int((enc["labels"] != IGNORE_INDEX).sum())
    (total / count).backward()
    grads = {n for n, p in critic.named_parameters() if p.grad is not None}
    assert grads and all(".lora_" in n or n.startswith("projector.") for n in grads)
    assert any(".lora_B" in n for n in grads) and "projector.markers" in grads
    assert all(not p.requires_grad for n, p in critic.named_parameters()
               if ".lora_" not in n and not n.startswith("projector."))


def test_check_llava_dir_errors(tmp_path, llava_dir):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        check_llava_dir(tmp_path / "nope")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "llama"}))
    with pytest.raises(ValueError, match="expected 'llava'"):
        check_llava_dir(tmp_path)
    assert check_llava_dir(llava_dir) == llava_dir


# --------------------------------------------------- compact backbones
def test_tokenizer_handles_words_it_never_saw(tokenizer):
    text = "The goal is to reach a coffee-button behind a wall. Answer: 2"
    ids = tokenizer(text, add_special_tokens=False)["input_ids"]
    assert tokenizer.unk_token_id not in ids and tokenizer.decode(ids) == text


def test_compact_backbone_save_load_gives_the_same_model(tokenizer, tmp_path):
    torch.manual_seed(0)
    enc = CompactVisionEncoder(channels=8, dim=16)
    grid = enc(torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8))
    assert grid.shape == (2, 4, 4, 16)
    lm = build_compact_lm(tokenizer, CompactConfig(lm_dim=32, lm_layers=1, lm_heads=2, lm_ffn=64, max_positions=256))
    path = save_compact_backbone(tmp_path / "bb", enc, lm, tokenizer)
    a = load_compact_critic(path, tokens_per_frame=4, seed=3)
    b = load_compact_critic(path, tokens_per_frame=4, seed=3)
    assert a.projector.num_tokens(5) == 2 * (1 + 5 * 4)
    frames = torch.randint(0, 256, (1, 2, 5, 3, 32, 32), dtype=torch.uint8)
    tok = a.tokenize(["<video> which?"], ["Answer: 1"])
    with torch.no_grad():
        la, _ = a(**tok, features=a.encode_frames(frames))
        lb, _ = b(**tok, features=b.encode_frames(frames))
    assert torch.equal(la, lb)  # same backbone from disk, same seeded projector/adapters
    b.load_trainable_state_dict({k: v + 0.1 for k, v in a.trainable_state_dict().items()})
    with torch.no_grad():
        assert not torch.equal(b(**tok, features=b.encode_frames(frames))[0], la)
    with pytest.raises(FileNotFoundError, match="vision.json is missing"):
        (path / "vision.json").unlink()
        load_compact_critic(path)
    with pytest.raises(ValueError, match="uint8"):
        a.encode_frames(frames.float())


def test_projector_single_trajectory_and_feature_stats_are_saved(tokenizer, tmp_path):
    from rlaif.critic import VideoProjector, mlp2x_gelu

    torch.manual_seed(0)
    proj = VideoProjector(mlp2x_gelu(6, 8), 8, tokens_per_frame=1, max_frames=4)
    feats = torch.randn(3, 2, 4, 1, 6) * 5 + 2
    assert proj(feats).shape == (3, 2 * (1 + 4), 8) and proj(feats[:, :1]).shape == (3, 1 + 4, 8)
    proj.set_feature_stats(feats)
    z = (feats - proj.feature_mean) / proj.feature_std
    assert torch.allclose(z.reshape(-1, 6).mean(0), torch.zeros(6), atol=1e-5)
    fresh = VideoProjector(mlp2x_gelu(6, 8), 8, tokens_per_frame=1, max_frames=4)
    fresh.load_state_dict(proj.state_dict())  # (C,) statistics load into the scalar defaults
    assert torch.equal(fresh(feats), proj(feats))
    with pytest.raises(ValueError, match="1 or 2 trajectories"):
        proj(torch.randn(1, 3, 4, 1, 6))


def test_caption_examples_caption_both_trajectories_of_a_pair():
    from rlaif.critic.compact import caption_examples

    entries = [{"id": "a", "task": "reach", "descriptions": ["Trajectory 1 completes the task; it is done from "
                                                             "frame 3 of 8.", "Trajectory 2 does not complete the "
                                                             "task; it ends with some progress."]}]
    ex = caption_examples(entries)
    assert len(ex) == 1 and ex[0][0] == 0
    assert "<video>" in ex[0][1] and "two robot trajectories" in ex[0][1]
    assert ex[0][2].startswith("Trajectory 1 completes") and "Trajectory 2 does not" in ex[0][2]
    assert "Answer" not in ex[0][2] and "better" not in ex[0][2]  # no comparison, no verdict
    with pytest.raises(ValueError, match="no 'descriptions'"):
        caption_examples([{"id": "old", "task": "reach"}])


def test_lora_adapters_stay_float32_on_a_half_precision_base():
    layer = LoRALinear(nn.Linear(8, 4).to(torch.bfloat16), rank=2)
    assert layer.lora_A.dtype == torch.float32 and layer.base.weight.dtype == torch.bfloat16
    x = torch.randn(3, 8, dtype=torch.bfloat16)
    assert layer(x).dtype == torch.bfloat16 and torch.equal(layer(x), layer.base(x))


def test_pick_pairs_spreads_over_tasks_and_skips_ties():
    from rlaif.critic.evaluate import pick_pairs

    entries = [{"task": t, "verdict": v} for t in ("a", "b", "c") for v in (1, 2, 0, 1)]
    picked = pick_pairs(entries, 6)
    assert len(picked) == 6 and all(entries[i]["verdict"] != 0 for i in picked)
    assert sorted(entries[i]["task"] for i in picked) == ["a", "a", "b", "b", "c", "c"]
    assert pick_pairs(entries, 6) == picked and len(pick_pairs(entries, None)) == 9


def test_both_orders_verdict_cancels_a_position_bias_and_judge_swapped_flips_the_videos():
    from rlaif.critic.evaluate import both_orders_verdict, judge_swapped, score

    # a critic that prefers trajectory 2 by a bias b in both orders, plus the true signal s of the pair
    def record(truth, s, b=3.0):
        given = [0.0, b + s]  # log p(1), log p(2) shown as given
        swapped = [0.0, b - s]  # shown swapped, the better one of "2" above is now "1"
        return {"truth": truth, "binary_logp": given, "binary_verdict": 2, "swapped": {"binary_logp": swapped}}

    records = [record(2, 0.5), record(1, -0.5), record(1, -2.0), record(2, 1.0)]
    assert [both_orders_verdict(r) for r in records] == [2, 1, 1, 2]
    assert score("x", records, binary=True).correct == 2  # single order: the bias says 2 every time
    assert score("x", records, both_orders=True).correct == 4

    class Recorder:  # stands in for the critic: remembers the videos it is shown
        seen = []

        def encode_frames(self, frames):
            Recorder.seen.append(frames.clone())
            return frames

        def generate(self, prompts, features, max_new_tokens):
            return ["Answer: 1"] * len(prompts)

        def choice_logits(self, prompts, prefixes, choices, features):
            return torch.tensor([[0.0, -1.0]] * len(prompts))

    class Split:
        split = "test"
        items = [{"frames": torch.stack([torch.full((1, 1), 10 * i), torch.full((1, 1), 10 * i + 1)]),
                  "prompt": "p"} for i in range(3)]

        def __getitem__(self, i):
            return self.items[i]

    done = [{"index": 0, "swapped": {"binary_logp": [0.0, 0.0]}}, {"index": 1}, {"index": 2}]
    judge_swapped(Recorder(), Split(), done, progress=False)
    assert len(Recorder.seen) == 1 and Recorder.seen[0].shape[0] == 2  # the record already judged is skipped
    assert Recorder.seen[0][:, 0].flatten().tolist() == [11, 21] and Recorder.seen[0][:, 1].flatten().tolist() == [10, 20]
    assert done[1]["swapped"] == {"reply": "Answer: 1", "verdict": 1, "binary_logp": [0.0, -1.0]}


def test_choice_logits_score_the_verdict_token(tokenizer, llava_dir):
    from rlaif.critic.evaluate import binary_prefix

    critic = load_llava_critic(llava_dir, lora=None, tokens_per_frame=4)
    frames = torch.randint(0, 256, (2, 2, 3, 3, 32, 32), dtype=torch.uint8)
    prompts = ["<video>\nWhich is better?", "Compare <video>"]
    prefixes = [binary_prefix("Trajectory 1 is better. Answer: 0 then more"), binary_prefix("no verdict here")]
    assert prefixes == ["Trajectory 1 is better. Answer:", "no verdict here\nAnswer:"]
    lp = critic.choice_logits(prompts, prefixes, [" 1", " 2"], frames=frames)
    assert lp.shape == (2, 2) and bool((lp <= 0).all())
    # Same numbers as a direct forward pass on prompt + prefix + " 1".
    enc = critic.tokenize([prompts[0]], [prefixes[0] + " 1"])
    ids = enc["input_ids"][0].tolist()
    emb, mask, _ = critic._embed(enc["input_ids"], enc["attention_mask"], critic.encode_frames(frames[:1]))
    with torch.no_grad():
        logits = critic.lm(inputs_embeds=emb, attention_mask=mask).logits[0].log_softmax(-1)
    one = ids[-2]  # the " 1" token, before EOS
    n_video = emb.shape[1] - len(ids)
    assert torch.allclose(logits[len(ids) + n_video - 3, one], lp[0, 0], atol=1e-5)


def test_wilson_interval_matches_the_formula():
    from rlaif.critic.evaluate import wilson_interval

    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert all(x != x for x in wilson_interval(0, 0))  # nan for no pairs


def test_feature_probe_reads_a_linear_signal_and_is_blind_to_noise():
    from rlaif.critic.diagnostics import feature_probe

    g = torch.Generator().manual_seed(0)
    feats = torch.randn(200, 2, 3, 1, 8, generator=g)
    verdicts = [2 if float(feats[i, 1, :, 0, 0].sum() - feats[i, 0, :, 0, 0].sum()) > 0 else 1 for i in range(200)]
    entries = [{"verdict": v, "task": "a" if i % 3 else "b"} for i, v in enumerate(verdicts)]
    probe = feature_probe(feats[:150], entries[:150], {"test": (feats[150:], entries[150:])}, steps=400)
    assert probe["train"]["accuracy"] > 0.9 and probe["test"]["accuracy"] > 0.85
    per_task = probe["test"]["per_task"]  # the split's accuracy, divided by task
    assert set(per_task) == {"a", "b"} and sum(r["pairs"] for r in per_task.values()) == probe["test"]["pairs"]
    assert sum(r["accuracy"] * r["pairs"] for r in per_task.values()) == pytest.approx(
        probe["test"]["accuracy"] * probe["test"]["pairs"])
    noise = [{"verdict": int(v)} for v in torch.randint(1, 3, (200,), generator=g)]
    blind = feature_probe(feats[:150], noise[:150], {"test": (feats[150:], noise[150:])}, steps=400)
    assert blind["test"]["accuracy"] < 0.75


def test_select_probe_decay_chooses_on_held_out_groups_and_fails_clearly():
    from rlaif.critic.diagnostics import feature_probe, select_probe_decay

    g = torch.Generator().manual_seed(1)
    feats = torch.randn(120, 2, 4, 1, 16, generator=g)  # one frame-feature carries the verdict, 63 are noise
    verdicts = [2 if float(feats[i, 1, 0, 0, 0] - feats[i, 0, 0, 0, 0]) > 0 else 1 for i in range(120)]
    entries = [{"verdict": v, "task": f"t{i % 4}"} for i, v in enumerate(verdicts)]
    groups = [i % 4 % 2 for i in range(120)]
    chosen = select_probe_decay(feats, entries, groups, decays=(1e-3, 1e-1, 100.0), steps=200)
    assert set(chosen["scores"]) == {"0.001", "0.1", "100.0"}
    assert chosen["scores"][str(chosen["decay"])] == max(chosen["scores"].values())
    assert chosen["decay"] != 100.0 and chosen["scores"]["100.0"] < chosen["scores"][str(chosen["decay"])]
    # each score is the mean of the probes fitted without one group and read on it
    held = [i for i in range(120) if groups[i] == 0]
    fit = [i for i in range(120) if groups[i] == 1]
    one = feature_probe(feats[fit], [entries[i] for i in fit], {"h": (feats[held], [entries[i] for i in held])},
                        steps=200, weight_decay=0.1)["h"]["accuracy"]
    other = feature_probe(feats[held], [entries[i] for i in held], {"h": (feats[fit], [entries[i] for i in fit])},
                          steps=200, weight_decay=0.1)["h"]["accuracy"]
    assert chosen["scores"]["0.1"] == pytest.approx((one + other) / 2)
    with pytest.raises(ValueError, match="at least 2 groups"):
        select_probe_decay(feats, entries, [0] * 120)
    with pytest.raises(ValueError, match="one per training pair"):
        select_probe_decay(feats, entries, [0, 1])


def test_frame_score_probe_reads_what_a_linear_probe_cannot():
    """The verdict follows how far a frame's feature is from 0 (a nonlinear signal): the MLP reader of frames
    learns it, the linear probe cannot."""
    from rlaif.critic.diagnostics import feature_probe, frame_score_probe

    g = torch.Generator().manual_seed(2)
    feats = torch.randn(400, 2, 3, 1, 2, generator=g)
    far = feats[:, :, :, 0, 0].abs().sum(-1)
    entries = [{"verdict": 2 if float(far[i, 1]) > float(far[i, 0]) else 1, "task": "a"} for i in range(400)]
    evals = {"test": (feats[300:], entries[300:])}
    mlp = frame_score_probe(feats[:300], entries[:300], evals, steps=600)
    linear = feature_probe(feats[:300], entries[:300], evals, steps=400)
    assert mlp["test"]["accuracy"] > 0.85 and linear["test"]["accuracy"] < 0.7
    assert mlp["test"]["pairs"] == 100 and mlp["train"]["pairs"] == 300


def test_frame_reader_reads_each_frames_word_and_applies_the_rule():
    from rlaif.critic.diagnostics import frame_reader_probe
    from rlaif.data.outcome import ShownFrames, frame_oracle, preference_to_verdict

    g = torch.Generator().manual_seed(0)
    levels = torch.tensor([0.1, 0.4, 0.6, 0.9])

    def sample(n):
        words = torch.randint(0, 5, (n, 2, 3), generator=g)  # 4 = success, else a progress level
        entries = []
        for w in words:
            shown = [{"steps": [10, 20, 30], "success": [bool(x == 4) for x in w[k]],
                      "progress": [float(levels[min(int(x), 3)]) for x in w[k]]} for k in range(2)]
            v = preference_to_verdict(frame_oracle(*(ShownFrames.from_dict(d) for d in shown)))
            entries.append({"shown": shown, "verdict": v})
        feats = torch.nn.functional.one_hot(words, 5).float() * 3 + 0.3 * torch.randn(n, 2, 3, 5, generator=g)
        return feats.unsqueeze(3), entries  # (N, 2, K, P=1, C)

    (ftr, etr), (fte, ete) = sample(300), sample(100)
    probe = frame_reader_probe(ftr, etr, {"test": (fte, ete)}, steps=300)
    assert probe["test"]["word_accuracy"] > 0.95 and probe["test"]["accuracy"] > 0.9
    assert probe["test"]["pairs"] == sum(e["verdict"] != 0 for e in ete)
    blind = frame_reader_probe(torch.randn_like(ftr), etr, {"test": (torch.randn_like(fte), ete)}, steps=300)
    assert blind["test"]["word_accuracy"] < 0.4 and blind["test"]["accuracy"] < 0.75


def test_frame_transcript_is_laid_out_like_the_video_tokens():
    from rlaif.critic.compact import FRAME_WORDS, frame_transcript, lm_pretraining_text, train_tokenizer
    from rlaif.data.templates import VIDEO_TOKEN

    shown = [{"steps": [0, 10, 20], "success": [False, True, True], "progress": [0.1, 1.0, 1.0]},
             {"steps": [0, 10, 20], "success": [False, False, False], "progress": [0.1, 0.3, 0.6]}]
    entry = {"id": "x", "shown": shown,
             "conversations": [{"from": "human", "value": f"{VIDEO_TOKEN}\nWhich is better?"},
                               {"from": "gpt", "value": "Trajectory 1 completes the task.\nAnswer: 1"}]}
    assert frame_transcript(entry) == "<traj1><little><done><done><traj2><little><some><good>"
    text = lm_pretraining_text([entry], transcript_tokens_per_frame=2)[0]
    tok = train_tokenizer([text] * 4, vocab_size=300, extra_tokens=FRAME_WORDS)
    pieces = tok.convert_ids_to_tokens(tok(text)["input_ids"])
    start = pieces.index("<traj1>")
    assert pieces[start - 1] != "Ġ"  # nothing between the text before the video and its first marker
    assert pieces[start:start + 2 * (1 + 3 * 2)] == (["<traj1>"] + ["<little>"] * 2 + ["<done>"] * 4 + ["<traj2>"]
                                                      + ["<little>"] * 2 + ["<some>"] * 2 + ["<good>"] * 2)
    assert VIDEO_TOKEN not in lm_pretraining_text([entry])[0]
    with pytest.raises(ValueError, match="no 'shown'"):
        frame_transcript({"id": "old"})


def test_random_colour_permutes_channels_per_image_and_is_seeded():
    from rlaif.utils.image import random_colour

    x = torch.zeros(64, 3, 4, 4, dtype=torch.uint8)
    x[:, 0] = 200  # a red image
    assert random_colour(x, 0.0) is x
    a = random_colour(x, 0.3, torch.Generator().manual_seed(0))
    b = random_colour(x, 0.3, torch.Generator().manual_seed(0))
    assert a.dtype == torch.uint8 and a.shape == x.shape and torch.equal(a, b)
    brightest = a.float().mean((2, 3)).argmax(1)  # where the red went, per image
    assert set(brightest.tolist()) == {0, 1, 2}
    assert int((a.float().mean((2, 3)).max(1).values - 200).abs().max()) <= 200 * 0.3 + 255 * 0.3 / 4 + 1
    with pytest.raises(ValueError, match="RGB"):
        random_colour(torch.zeros(1, 4, 2, 2, dtype=torch.uint8), 0.5)


def test_pretrain_vision_centres_targets_per_task_and_reverses_the_task_gradient():
    from rlaif.critic.compact import CompactVisionEncoder, _GradReverse, pretrain_vision

    x = torch.ones(3, requires_grad=True)
    (_GradReverse.apply(x, 0.5) * torch.tensor([1.0, 2.0, 3.0])).sum().backward()
    assert torch.allclose(x.grad, torch.tensor([-0.5, -1.0, -1.5]))  # identity forward, reversed gradient
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 255, (16, 3, 16, 16), dtype=torch.uint8, generator=g)
    targets = torch.randn(16, 2, generator=g)
    groups = torch.tensor([0] * 8 + [1] * 8)
    targets[8:] += 10.0  # task 1's mean is far away: centring removes it
    enc = CompactVisionEncoder(channels=8, dim=16)
    losses, _ = pretrain_vision(enc, frames, targets, steps=3, batch_size=4, weights=torch.ones(2), groups=groups,
                                centre_groups=True, adversary=1.0, progress=False)
    assert len(losses) == 3 and all(l == l for l in losses)
    # centred targets have a loss of order 1 per dimension from the start; uncentred ones carry the gap
    plain, _ = pretrain_vision(CompactVisionEncoder(channels=8, dim=16), frames, targets, steps=1, batch_size=16,
                               weights=torch.ones(2), progress=False)
    centred, _ = pretrain_vision(CompactVisionEncoder(channels=8, dim=16), frames, targets, steps=1, batch_size=16,
                                 weights=torch.ones(2), groups=groups, centre_groups=True, progress=False)
    assert centred[0] < plain[0]
    with pytest.raises(ValueError, match="groups"):
        pretrain_vision(enc, frames, targets, steps=1, weights=torch.ones(2), adversary=1.0, progress=False)
    # ema: the same training trajectory, but the moving average of the iterates is returned
    runs = {}
    for decay in (0.0, 0.5):
        torch.manual_seed(1)
        e = CompactVisionEncoder(channels=8, dim=16)
        start = [p.detach().clone() for p in e.parameters()]
        curve, _ = pretrain_vision(e, frames, targets, steps=4, batch_size=4, weights=torch.ones(2), ema=decay,
                                   progress=False)
        runs[decay] = (curve, [p.detach().clone() for p in e.parameters()], start)
    assert runs[0.0][0] == runs[0.5][0]  # identical losses: averaging does not change the steps
    last, averaged, start = runs[0.0][1][0], runs[0.5][1][0], runs[0.5][2][0]
    assert not torch.equal(last, averaged) and not torch.equal(averaged, start)
    with pytest.raises(ValueError, match="decay in"):
        pretrain_vision(enc, frames, targets, steps=1, weights=torch.ones(2), ema=1.5, progress=False)


def test_pretrain_vision_pair_loss_reaches_the_encoder_and_refuses_ties():
    from rlaif.critic.compact import CompactVisionEncoder, pretrain_vision

    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 255, (16, 3, 16, 16), dtype=torch.uint8, generator=g)
    targets = torch.randn(16, 2, generator=g)
    dark = torch.randint(0, 60, (12, 1, 4, 3, 16, 16), dtype=torch.uint8, generator=g)
    pair_frames = torch.cat([dark, dark + 180], 1)  # trajectory 2 bright: the better one
    verdicts = torch.full((12,), 2)
    after = {}
    for use in (False, True):
        torch.manual_seed(1)
        e = CompactVisionEncoder(channels=8, dim=16)
        # one step: both runs draw the same target batch, so only the pair loss's gradient can tell them apart
        curve, _ = pretrain_vision(e, frames, targets, steps=1, batch_size=4, weights=torch.ones(2),
                                   pairs=(pair_frames, verdicts) if use else None, pair_batch=4, progress=False)
        assert len(curve) == 1 and all(l == l for l in curve)
        after[use] = next(e.parameters()).detach().clone()
    assert not torch.equal(after[False], after[True])  # the pair loss's gradient reaches the encoder
    with pytest.raises(ValueError, match="no ties"):
        pretrain_vision(CompactVisionEncoder(channels=8, dim=16), frames, targets, steps=1, weights=torch.ones(2),
                        pairs=(pair_frames, torch.zeros(12, dtype=torch.long)), progress=False)
    with pytest.raises(ValueError, match="no ties"):
        pretrain_vision(CompactVisionEncoder(channels=8, dim=16), frames, targets, steps=1, weights=torch.ones(2),
                        pairs=(pair_frames[:, 0], verdicts), progress=False)


def test_a_vision_ensemble_concatenates_its_members_and_its_head_averages_theirs(tmp_path):
    from rlaif.critic.compact import (CompactVisionEncoder, VisionEnsemble, VisionHead, build_vision_encoder,
                                      load_vision_head)

    torch.manual_seed(0)
    members = [CompactVisionEncoder(channels=8, dim=16) for _ in range(3)]
    ens = VisionEnsemble(members).eval()
    frames = torch.randint(0, 255, (5, 3, 16, 16), dtype=torch.uint8)
    grid = ens(frames)
    assert grid.shape == (5, 2, 2, 48) and ens.hidden_size == 48 and ens.config["members"] == 3
    for j, m in enumerate(members):  # member j's features, in its own slice
        assert torch.allclose(grid[..., 16 * j:16 * (j + 1)], m.eval()(frames))
    heads = [VisionHead(16, 4) for _ in range(3)]
    for h in heads:
        h.mean.fill_(2.0)
        h.std.fill_(3.0)
    avg = VisionHead.average(heads)
    pooled = grid.mean((1, 2))
    want = torch.stack([h.predict(pooled[:, 16 * j:16 * (j + 1)]) for j, h in enumerate(heads)]).mean(0)
    assert torch.allclose(avg.predict(pooled), want, atol=1e-5)
    # saved and loaded back through vision.json's "members"
    from safetensors.torch import save_file
    save_file({k: v.contiguous() for k, v in ens.state_dict().items()}, str(tmp_path / "vision.safetensors"))
    save_file({k: v.contiguous() for k, v in avg.state_dict().items()}, str(tmp_path / "vision_head.safetensors"))
    (tmp_path / "vision.json").write_text(json.dumps(ens.config))
    back, head = load_vision_head(tmp_path)
    assert isinstance(back, VisionEnsemble) and torch.allclose(back(frames), grid)
    assert torch.allclose(head.predict(pooled), want, atol=1e-5)
    assert isinstance(build_vision_encoder({"channels": 8, "dim": 16}), CompactVisionEncoder)
    with pytest.raises(ValueError, match="at least 2"):
        VisionEnsemble(members[:1])
    with pytest.raises(ValueError, match="members must be >= 1"):
        build_vision_encoder({"channels": 8, "dim": 16, "members": 0})


def test_named_vision_weightings():
    from rlaif.critic.compact import VISION_TARGETS, weights_for

    rule, positions = weights_for("rule"), weights_for("positions")
    pos = [i for i, n in enumerate(VISION_TARGETS) if n.startswith(("hand_", "obj_", "gripper")) and n != "obj_to_target"]
    assert len(pos) == 7 and rule[pos].eq(0.25).all() and positions[pos].eq(4.0).all()
    assert positions[:2].eq(1.0).all() and rule[:2].eq(4.0).all() and weights_for("uniform").eq(1.0).all()
    with pytest.raises(ValueError, match="one of"):
        weights_for("position")


def _bench_module(name: str):
    """A benchmark script as a module (``benchmarks/`` on the path while it loads its siblings)."""
    import importlib.util
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        spec = importlib.util.spec_from_file_location(name, bench / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(bench))
    return module


def test_critic_fold_chain_reads_the_critique_and_the_judgement_where_it_says_comparable(tmp_path):
    """critic_fold_chain.py's reading of an evaluation: each Table 1 file's accuracy per split, the generation
    diagnostics, and the binary judgement in both orders (its margin less the exchanged order's) split by what free
    generation answered on the decided pairs; bad arguments are refused before any stage runs."""
    chain = _bench_module("critic_fold_chain")
    ev = tmp_path / "eval"
    (ev / "replies" / "criticgpt").mkdir(parents=True)
    for i, name in enumerate(chain.READINGS.values()):
        column = {"accuracy": 0.5 + i / 10, "pairs": 3}
        (ev / f"{name}.json").write_text(json.dumps({"CriticGPT": {"train": column, "test": column}}))
    gen = {"said_tie": 1 / 3, "committed": {"accuracy": 1.0}, "says_1": 0.5, "truth_1": 0.5, "claims_true": 0.7,
           "follows_claims": 0.9}
    (ev / "diagnostics.json").write_text(json.dumps({"generation": {"train": gen, "test": gen}}))

    def reply(truth, verdict, logp, swapped):
        return {"truth": truth, "verdict": verdict, "direct_logp": logp, "swapped": {"direct_logp": swapped}}

    rows = [reply(1, 0, [-0.1, -2.0], [-0.5, -0.6]),  # says comparable; both orders: 1.9 - 0.1 > 0, trajectory 1: right
            reply(2, 0, [-0.1, -2.0], [-3.0, -0.1]),  # says comparable; 1.9 + 2.9 > 0, trajectory 1: wrong
            reply(2, 2, [-2.0, -0.1], [-0.1, -2.0]),  # names one; both orders say 2: right
            reply(0, 1, [-0.1, -2.0], [-2.0, -0.1])]  # a tie in the truth: not scored
    for split in ("train", "test"):
        (ev / "replies" / "criticgpt" / f"{split}.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    got = chain.read_design(ev)
    assert set(got) == {"train", "heldout"}
    assert [got["heldout"][k] for k in chain.READINGS] == pytest.approx([0.5, 0.6, 0.7, 0.8, 0.9])
    assert got["heldout"]["pairs"] == 3 and got["heldout"]["said_comparable"] == pytest.approx(1 / 3)
    assert got["heldout"]["by_free_answer"] == {"said_comparable": {"pairs": 2, "direct_both_orders": 0.5},
                                                "named_one": {"pairs": 1, "direct_both_orders": 1.0}}
    store = tmp_path / "store"
    for args, match in ((["--designs", "base,cot"], "unknown"), (["--fold", "4"], "between 0 and 3"),
                        ([], "no store.json")):
        with pytest.raises(SystemExit, match=match):
            chain.main(["--store", str(store), "--work", str(tmp_path / "work"), *args])
    assert not (tmp_path / "work").exists()


def test_critic_seeds_keeps_the_rows_of_seeds_already_measured_with_the_same_settings(tmp_path, monkeypatch):
    """critic_seeds.py writes its result after every seed (``complete`` once every seed asked for is in), and with
    --keep-results reuses the rows of an earlier result made with the same settings, refusing one made otherwise."""
    seeds = _bench_module("critic_seeds")
    import _common

    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    settings = {"preset": "cpu", "overrides": "", "segment": 125, "frames": 25, "pairs": 256,
                "agent_tasks": ["handle-press", "button-press-topdown"]}
    row = {"seed": 0, **{k: 0.5 for k in seeds.KEYS}, "test_pairs": 364, "agent_segments_pairs": 200}
    seeds.write_rows("cs", settings, [row], [0, 1, 2], "cmd")
    written = json.loads((tmp_path / "cs.json").read_text())
    assert not written["complete"] and written["mean"]["test"] == 0.5 and written["settings"] == settings
    assert seeds.kept_rows(tmp_path / "cs.json", settings) == {0: row}
    assert seeds.kept_rows(tmp_path / "none.json", settings) == {}
    with pytest.raises(SystemExit, match="other settings"):
        seeds.kept_rows(tmp_path / "cs.json", {**settings, "pairs": 128})
    seeds.write_rows("cs", settings, [row, {**row, "seed": 1, "test": 0.7}], [0, 1], "cmd")
    written = json.loads((tmp_path / "cs.json").read_text())
    assert written["complete"] and written["mean"]["test"] == pytest.approx(0.6)


def test_critic_seeds_reads_train_per_pair_kind_when_the_split_mixes_sources(tmp_path):
    """train_per_kind: Train's both-orders binary judgement per pair kind, from the run's Table 1 replies;
    None for a graded-only train split."""
    seeds = _bench_module("critic_seeds")
    entries = [{"id": "a", "sources": ["graded", "graded"], "verdict": 1},
               {"id": "b", "sources": ["snapshots", "graded"], "verdict": 1},
               {"id": "c", "sources": ["snapshots", "graded"], "verdict": 1},
               {"id": "d", "sources": ["snapshots", "snapshots"], "verdict": 0}]
    (tmp_path / "dataset").mkdir()
    (tmp_path / "dataset" / "train.json").write_text(json.dumps(entries))
    right, wrong = {"direct_logp": [-0.1, -2.0], "swapped": {"direct_logp": [-2.0, -0.1]}}, \
        {"direct_logp": [-2.0, -0.1], "swapped": {"direct_logp": [-0.1, -2.0]}}  # say 1, say 2 (both orders)
    records = [{"id": "a", "truth": 1, **right}, {"id": "b", "truth": 1, **right}, {"id": "c", "truth": 1, **wrong},
               {"id": "d", "truth": 0, **wrong}]  # d: a tie, not scored
    replies = tmp_path / "table1" / "replies" / "criticgpt"
    replies.mkdir(parents=True)
    (replies / "train.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    got = seeds.train_per_kind(tmp_path)
    assert {k: {"accuracy": v["accuracy"], "pairs": v["pairs"]} for k, v in got.items()} == \
        {"graded": {"accuracy": 1.0, "pairs": 1}, "graded+snapshots": {"accuracy": 0.5, "pairs": 2}}
    (tmp_path / "dataset" / "train.json").write_text(json.dumps(entries[:1]))
    assert seeds.train_per_kind(tmp_path) is None
