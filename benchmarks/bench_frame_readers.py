"""Per-frame readers against the linear probe (baseline: the diagnostics' frame reader, same run), on a critic
run's frozen features: a reader that also sees the other trajectory's same frame, one with trajectory means, MLPs.

    python benchmarks/bench_frame_readers.py RUN DATASET   # e.g. runs/critic_w8 runs/ds_val4; prints and writes JSON
"""
import sys, json, time
from pathlib import Path
import torch, torch.nn.functional as F
from safetensors.torch import save_file, load_file
from rlaif.critic.checkpoint import load_run_critic
from rlaif.critic.data import encode_split
from rlaif.data.dataset import InstructionDataset
from rlaif.critic import diagnostics as D

torch.set_num_threads(1)
run, ds = sys.argv[1], sys.argv[2]
cache = Path(run) / "reader_features.safetensors"
splits = ["train", "test", "plate-slide-side"]
data = {s: InstructionDataset(ds, s, check_videos=False) for s in splits}
if cache.exists():
    feats = load_file(str(cache))
else:
    critic = load_run_critic(run)
    feats = {s: encode_split(critic, data[s], progress=False) for s in splits}
    save_file(feats, str(cache))
tr, tre = feats["train"], data["train"].entries
evals = {s: (feats[s], data[s].entries) for s in splits if s != "train"}
out = {"probe": D.feature_probe(tr, tre, evals), "frame_reader": D.frame_reader_probe(tr, tre, evals)}

def rel(f):  # (N,2,K,P,C) -> (N,2,K,2C): own frame, own minus the other trajectory's same frame
    x = f.float().mean(3)
    return torch.cat([x, x - x.flip(1)], -1)
def pooled(f):  # own frame, own frame minus own trajectory mean, other trajectory's mean difference
    x = f.float().mean(3)
    m = x.mean(2, keepdim=True).expand_as(x)
    return torch.cat([x, x - m, m - m.flip(1)], -1)

def reader(fn, steps=600, seed=0, hidden=0):
    x = fn(tr); y = D._frame_words(tre).reshape(-1); x = x.reshape(-1, x.shape[-1])
    mean, std = x.mean(0), x.std(0).clamp(min=1e-4)
    g = torch.Generator().manual_seed(seed); torch.manual_seed(seed)
    head = torch.nn.Linear(x.shape[1], 5) if not hidden else torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.GELU(), torch.nn.Linear(hidden, 5))
    opt = torch.optim.Adam(head.parameters(), lr=1e-2 if not hidden else 3e-3, weight_decay=1e-4)
    for _ in range(steps):
        b = torch.randint(len(x), (512,), generator=g)
        loss = F.cross_entropy(head((x[b] - mean) / std), y[b]); opt.zero_grad(); loss.backward(); opt.step()
    res = {}
    for name, (f, ents) in {"train": (tr, tre), **evals}.items():
        with torch.no_grad(): said = head((fn(f) - mean) / std).argmax(-1)
        ids = D._non_tie(ents)
        c = sum(D._verdict_from_words(said[i], ents[i]) == ents[i]["verdict"] for i in ids)
        res[name] = round(c / len(ids), 3)
    return res
out["frame_reader_rel"] = reader(rel)
out["frame_reader_pooled"] = reader(pooled)
out["frame_reader_mlp"] = reader(lambda f: f.float().mean(3), steps=1500, hidden=256)
out["frame_reader_rel_mlp"] = reader(rel, steps=1500, hidden=256)
short = {k: {s: (v[s]["accuracy"] if isinstance(v[s], dict) else v[s]) for s in v} for k, v in out.items()}
print(json.dumps(short, indent=1))
base = short["frame_reader"]
for name, row in short.items():
    print(f"{name:24s} " + "  ".join(f"{s} {v:.3f} (x{v / base[s]:.2f})" for s, v in row.items()))
Path("benchmarks/results").mkdir(parents=True, exist_ok=True)
(Path("benchmarks/results") / "frame_readers.json").write_text(json.dumps({"run": run, "dataset": ds, "accuracy": short,
                                                                         "baseline": "frame_reader"}, indent=1))
