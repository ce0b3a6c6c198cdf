"""Time per DrQ-v2 update: ours (``DrQV2Loss`` + TorchRL ``SoftUpdate``) vs the original's structure.

The baseline, written below, follows ``facebookresearch/drqv2``'s
``DrQV2Agent.update`` line by line: ``RandomShiftsAug`` called on ``obs`` and
``next_obs`` separately, three Adam optimizers with PyTorch's default
(per-parameter) CPU implementation, ``update_critic`` then ``update_actor``,
``utils.soft_update_params`` as a Python loop. Same networks, same batch
(256, 84x84, frame stack 3), same machine, same run, timed round-robin so
that a shared machine's load drifts over all variants alike. Ours, as the
recipe runs it, differs only where the result is the same function: the
shift is an integer crop on uint8 (what bilinear sampling at integer offsets
computes), ``x / 255 - 0.5`` is folded into the first conv, the actor loss
backpropagates into the actor only (the original also computes and discards
the critic's weight gradients), foreach Adam. Variants: + channels-last
encoder, + ``torch.compile`` of the encoder.
Goal: ours <= 0.8x the baseline's time. Also end-to-end training frames/s of
``rlaif train-policy --agent drqv2`` (collection + updates) at a chosen size.

    python benchmarks/bench_drqv2.py [--batch 256] [--size 84] [--iters 5] [--threads 1] [--e2e-frames 80]
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import rlaif  # noqa: F401,E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from _common import print_table, write_json  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torch import nn  # noqa: E402
from torchrl.objectives import SoftUpdate  # noqa: E402

from rlaif.agents import Actor, Critic, DrQV2Loss, Encoder  # noqa: E402

ACTION_DIM = 4


# ---------------------------------------------------------------- the baseline
class RefAug(nn.Module):
    """drqv2.RandomShiftsAug, as written there."""

    def __init__(self, pad):
        super().__init__()
        self.pad = pad

    def forward(self, x):
        n, c, h, w = x.size()
        padding = tuple([self.pad] * 4)
        x = F.pad(x, padding, "replicate")
        eps = 1.0 / (h + 2 * self.pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * self.pad, device=x.device, dtype=x.dtype)[:h]
        arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
        base_grid = torch.cat([arange, arange.transpose(1, 0)], dim=2)
        base_grid = base_grid.unsqueeze(0).repeat(n, 1, 1, 1)
        shift = torch.randint(0, 2 * self.pad + 1, size=(n, 1, 1, 2), device=x.device, dtype=x.dtype)
        shift *= 2.0 / (h + 2 * self.pad)
        grid = base_grid + shift
        return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)


class RefAgent:
    """The structure of drqv2.DrQV2Agent.update (networks shared with ours: identical architectures)."""

    def __init__(self, size, lr=1e-4, tau=0.01, stddev=0.2, clip=0.3):
        repr_dim = Encoder.out_dim(size)
        self.encoder = Encoder(9)
        self.actor = Actor(repr_dim, ACTION_DIM)
        self.critic = Critic(repr_dim, ACTION_DIM)
        self.critic_target = Critic(repr_dim, ACTION_DIM)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.encoder_opt = torch.optim.Adam(self.encoder.parameters(), lr=lr, foreach=False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, foreach=False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, foreach=False)
        self.aug = RefAug(4)
        self.tau, self.stddev, self.clip = tau, stddev, clip

    def _sample(self, mu, clip):
        eps = torch.randn_like(mu) * self.stddev
        if clip is not None:
            eps = torch.clamp(eps, -clip, clip)
        x = mu + eps
        clamped = torch.clamp(x, -1 + 1e-6, 1 - 1e-6)
        return x - x.detach() + clamped.detach()

    def update_critic(self, obs, action, reward, discount, next_obs):
        with torch.no_grad():
            next_action = self._sample(self.actor(next_obs), self.clip)
            target_q1, target_q2 = self.critic_target(next_obs, next_action)
            target_v = torch.min(target_q1, target_q2)
            target_q = reward + (discount * target_v)
        q1, q2 = self.critic(obs, action)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.encoder_opt.zero_grad(set_to_none=True)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.encoder_opt.step()

    def update_actor(self, obs):
        action = self._sample(self.actor(obs), self.clip)
        q1, q2 = self.critic(obs, action)
        actor_loss = -torch.min(q1, q2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

    def update(self, batch):
        obs, action, reward, discount, next_obs = batch
        obs = self.aug(obs.float())
        next_obs = self.aug(next_obs.float())
        obs = self.encoder(obs)
        with torch.no_grad():
            next_obs = self.encoder(next_obs)
        self.update_critic(obs, action, reward, discount, next_obs)
        self.update_actor(obs.detach())
        for param, target_param in zip(self.critic.parameters(), self.critic_target.parameters()):
            target_param.data.copy_(self.tau * param.data + (1 - self.tau) * target_param.data)


# ---------------------------------------------------------------------- ours
class OursAgent:
    def __init__(self, size, *, channels_last=False, compile_=False, lr=1e-4):
        repr_dim = Encoder.out_dim(size)
        self.encoder = Encoder(9, channels_last=channels_last)
        actor, critic = Actor(repr_dim, ACTION_DIM), Critic(repr_dim, ACTION_DIM)
        if compile_:
            self.encoder.compile()  # in place, as the recipe's --compile does
        enc = self.encoder
        self.loss = DrQV2Loss(enc, actor, critic, stddev=0.2)
        self.updater = SoftUpdate(self.loss, tau=0.01)
        self.copt = torch.optim.Adam(list(self.encoder.parameters()) + list(self.loss.critic_params.values(True, True)),
                                     lr=lr, foreach=True)
        self.aopt = torch.optim.Adam(actor.parameters(), lr=lr, foreach=True)

    def update(self, batch):
        obs, action, reward, discount, next_obs = batch
        td = TensorDict({"pixels": obs, "action": action, "discount": discount, ("next", "pixels"): next_obs,
                         ("next", "reward"): reward}, [obs.shape[0]])
        self.loss.update(td, self.copt, self.aopt)
        self.updater.step()


def make_batch(b, size):
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 255, (b, 9, size, size), dtype=torch.uint8, generator=g)
    nxt = torch.randint(0, 255, (b, 9, size, size), dtype=torch.uint8, generator=g)
    return obs, torch.rand(b, ACTION_DIM, generator=g) * 2 - 1, torch.randn(b, 1, generator=g), \
        torch.full((b, 1), 0.99 ** 3), nxt


def time_interleaved(agents: dict, batch, iters: int, warmup: int) -> dict[str, float]:
    """Median seconds per update of each agent, measured round-robin (one update each per round), so that
    the load of a shared machine drifts over all of them alike."""
    for agent in agents.values():
        for _ in range(warmup):
            agent.update(batch)
    times = {k: [] for k in agents}
    for _ in range(iters):
        for k, agent in agents.items():
            t = time.perf_counter()
            agent.update(batch)
            times[k].append(time.perf_counter() - t)
    return {k: sorted(v)[len(v) // 2] for k, v in times.items()}


def end_to_end(frames_after_seed: int, size: int, batch: int, seed_frames: int) -> dict:
    """Frames/s of the recipe during the seed phase (collection only) and the learning phase."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        total = seed_frames + frames_after_seed
        cmd = [sys.executable, "-m", "rlaif_recipes.cli", "train-policy", "--out", str(out), "--agent", "drqv2",
               "--reward", "env", "--preset", "paper", "--frames", str(total), "--seed-frames", str(seed_frames),
               "--image-size", str(size), "--batch-size", str(batch), "--eval-every", str(10 * total),
               "--eval-episodes", "1", "--frames-per-batch", "10", "--no-eval-video", "--no-progress",
               "--replay-capacity", "20000", "--device", "auto"]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        wall = time.perf_counter() - t
        rows = [(int(r[0]), float(r[1])) for r in csv.reader(open(out / "logs" / "train_policy" / "scalars" / "train" / "fps.csv"))]
    # the logged fps is cumulative since the collector started: elapsed(frame) = (frame - first) / fps
    first = rows[0][0] - 20  # one batch of 10 steps x action repeat 2 before the first row
    elapsed = {f: (f - first) / fps for f, fps in rows}
    seed_end = max(f for f, _ in rows if f <= seed_frames)
    last = rows[-1][0]
    return {"collect_fps": seed_end / elapsed[seed_end] if elapsed[seed_end] else float("nan"),
            "train_fps": (last - seed_end) / (elapsed[last] - elapsed[seed_end]), "wall_s": wall,
            "frames": total, "seed_frames": seed_frames}


def replay_bytes(size: int, episode_steps: int = 250) -> dict:
    """Bytes per stored transition of FrameReplay (memmap files / rows) vs the stacked layouts."""
    from rlaif.agents import FrameReplay

    t = episode_steps
    batch = TensorDict({
        "pixels": torch.zeros(t, 3, size, size, dtype=torch.uint8), "action": torch.zeros(t, ACTION_DIM),
        "step_count": torch.arange(t).unsqueeze(-1),
        "next": {"pixels": torch.zeros(t, 3, size, size, dtype=torch.uint8), "reward": torch.zeros(t, 1),
                 "env_reward": torch.zeros(t, 1), "success": torch.zeros(t, 1, dtype=torch.bool),
                 "terminated": torch.zeros(t, 1, dtype=torch.bool), "truncated": torch.zeros(t, 1, dtype=torch.bool)},
    }, [t])
    with tempfile.TemporaryDirectory() as tmp:
        rb = FrameReplay(t + 1, stack=3, n_step=3, obs_keys=(), scratch_dir=tmp)
        rb.extend_batch(batch)
        files = sum(p.stat().st_size for p in Path(tmp).rglob("*.memmap"))
        per_row = rb.bytes_per_row()
    per_transition = files / t  # t transitions take t + 1 rows (the episode's first frame)
    frame = 3 * size * size
    drqv2 = 3 * frame + 4 * ACTION_DIM + 4 + 4  # the original stores the 9-channel stack, action, reward, discount
    torchrl = 2 * 3 * frame + 4 * ACTION_DIM + 4 + 3  # a transition buffer of stacked pixels and next pixels
    return {"image_size": size, "episode_steps": t, "bytes_per_row": per_row, "bytes_per_transition": per_transition,
            "drqv2_stacked_bytes_per_transition": drqv2, "torchrl_stacked_pair_bytes_per_transition": torchrl,
            "ratio_vs_drqv2": per_transition / drqv2, "ratio_vs_torchrl_pair": per_transition / torchrl}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--size", type=int, default=84)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--variants", default="ours,channels_last,compile",
                        help="ours: DrQV2Loss as used by the recipe; channels_last: + NHWC encoder; compile: + torch.compile")
    parser.add_argument("--e2e-frames", type=int, default=40, help="learning-phase frames of the end-to-end run (0: skip)")
    parser.add_argument("--e2e-seed-frames", type=int, default=400)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    batch = make_batch(args.batch, args.size)
    agents = {"baseline": RefAgent(args.size)}
    failed = {}
    for v in args.variants.split(","):
        torch.manual_seed(0)
        agent = OursAgent(args.size, channels_last=v in ("channels_last", "compile"), compile_=v == "compile")
        try:
            agent.update(batch)  # compiles, for the compiled variant
        except Exception as exc:  # noqa: BLE001  (report a variant that cannot run here, keep the others)
            failed[v] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
            continue
        agents[v] = agent
    times = time_interleaved(agents, batch, args.iters, args.warmup)
    ref = times["baseline"]
    rows = [["drqv2 reference structure (baseline)", ref * 1e3, 1.0]]
    payload = {"batch": args.batch, "image_size": args.size, "frame_stack": 3, "threads": args.threads,
               "iters": args.iters, "baseline_ms": ref * 1e3, "variants": {}, "failed": failed}
    for v, t in times.items():
        if v != "baseline":
            rows.append([f"ours: {v}", t * 1e3, t / ref])
            payload["variants"][v] = {"ms": t * 1e3, "ratio": t / ref}
    for v, why in failed.items():
        rows.append([f"ours: {v} (failed: {why[:60]})", float("nan"), float("nan")])
    print(f"\nDrQ-v2 update, batch {args.batch}, {args.size}x{args.size}, frame stack 3, {args.threads} thread(s), "
          f"median of {args.iters}")
    print_table(["update", "ms / update", "ratio to baseline"], rows)
    mem = replay_bytes(args.size)
    payload["replay_bytes"] = mem
    print(f"\nreplay, {args.size}x{args.size}, frame stack 3: {mem['bytes_per_transition']:.0f} B/transition stored "
          f"(frame once) vs {mem['drqv2_stacked_bytes_per_transition']} B in DrQ-v2's stacked layout "
          f"({mem['ratio_vs_drqv2']:.3f}x) and {mem['torchrl_stacked_pair_bytes_per_transition']} B for stacked "
          f"pixels + next pixels ({mem['ratio_vs_torchrl_pair']:.3f}x)")
    if args.e2e_frames > 0:
        e2e = end_to_end(args.e2e_frames, args.size, args.batch, args.e2e_seed_frames)
        payload["end_to_end"] = e2e
        print(f"\nend to end (rlaif train-policy --agent drqv2, {args.size}x{args.size}, batch {args.batch}): "
              f"collection {e2e['collect_fps']:.1f} frames/s, learning phase {e2e['train_fps']:.2f} frames/s")
    write_json("bench_drqv2", payload)


if __name__ == "__main__":
    main()
