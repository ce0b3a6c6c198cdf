import torch, time
from rlaif.critic.checkpoint import load_run_critic
from rlaif.critic.data import binary_examples, split_text, epoch_batches, take, encode_split
from rlaif.critic.training import micro_batches
from rlaif.data.dataset import InstructionDataset
torch.set_num_threads(1)
critic = load_run_critic("runs/critic_d8"); critic.train()
train = InstructionDataset("runs/ds_val4", "train", check_videos=False)
prompts, answers = split_text(train)
picked, bp, ba = binary_examples(train, 1.0, seed=0)
P, A = prompts + bp, answers + ba
sample_of = list(range(len(prompts))) + picked
batches = epoch_batches(len(P), 32, seed=0, epoch=0, drop_last=True)[:6]
need = sorted({sample_of[j] for b in batches for j in b})
from torch.utils.data import Subset
feats = {}
# encode only needed samples
import rlaif.critic.data as d
allf = None
def feat(rows):
    global allf
    if allf is None:
        allf = encode_split(critic, train, progress=False)
    return allf[rows]
tt = {"plain": 0.0, "grouped": 0.0}
for k, b in enumerate(batches):
    enc = critic.tokenize(take(P, b), take(A, b))
    f = feat([sample_of[j] for j in b])
    full = enc["input_ids"].shape[1]
    for mode in (("plain", "grouped") if k % 2 == 0 else ("grouped", "plain")):
        groups = [(list(range(s, s + 8)), full) for s in range(0, 32, 8)] if mode == "plain" else micro_batches(enc["attention_mask"], 8)
        t = time.perf_counter()
        for m, L in groups:
            loss, _ = critic(enc["input_ids"][m, :L], enc["attention_mask"][m, :L], enc["labels"][m, :L], f[m])
            loss.backward()
        tt[mode] += time.perf_counter() - t
        critic.zero_grad(set_to_none=True)
print({k: round(v / len(batches), 3) for k, v in tt.items()}, "ratio", round(tt["grouped"] / tt["plain"], 3))
