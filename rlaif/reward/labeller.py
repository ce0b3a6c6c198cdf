"""``CriticLabeller``: preference labels for segment pairs from a critic backend, cached by content.

A pair batch has batch size ``[N]`` with ``segment_0`` / ``segment_1`` (each
``[N, T]`` with at least ``pixels``); the labeller writes ``preference``
(float32 ``[N]``: 1.0 segment_1 better, 0.0 segment_0 better, 0.5 comparable,
NaN abstained), ``abstained`` (bool ``[N]``), and provenance: ``critic`` (the
backend's name), ``pair_hash`` and ``critic_text`` (the critic's reply where
there is one) as non-tensor entries.

Backends share one interface, ``label(pairs, hashes, segment_keys, pixels_key) -> list[Label]``:

* :class:`OracleBackend` - the dataset's ground-truth rule on god's-eye keys
  (``("next", "success")``, ``("next", "env_reward")``, ``("next", "info", ...)``
  in each segment), with B-Pref's simulated-teacher imperfections;
* :class:`RemoteBackend` - an OpenAI-compatible multimodal chat endpoint
  (vLLM, SGLang, ...), frames sent as PNG images;
* :class:`rlaif.critic.backend.CriticGPTBackend` - a fine-tuned CriticGPT, batched.

Labels are cached in a JSON-lines file keyed by a SHA-256 of the pair's pixels
and the backend's identity, so nothing is labelled twice and an interrupted
labelling run resumes where it stopped; abstentions are recorded, not guessed.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import random
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDictBase
from torchrl.envs.transforms import Transform

from rlaif.data.labels import ABSTAIN, Label  # noqa: F401  (re-exported: the labels' home is rlaif.data.labels)
from rlaif.data.outcome import PreferenceRule, compare_outcomes, segment_outcome, verdict_to_preference
from rlaif.data.templates import INSTRUCTIONS, QUESTIONS, parse_verdict
from rlaif.envs.tasks import get_task

__all__ = ["Label", "OracleBackend", "ReturnBackend", "RemoteBackend", "LabelCache", "CriticLabeller", "pair_hashes", "TEACHERS",
           "make_teacher"]


def pair_hashes(pairs: TensorDictBase, keys: tuple, salt: str) -> list[str]:
    """SHA-256 of each pair's two pixel tensors (and ``salt``: the backend identity)."""
    p0 = pairs.get(keys[0]).contiguous().cpu().numpy()
    p1 = pairs.get(keys[1]).contiguous().cpu().numpy()
    out = []
    for a, b in zip(p0, p1):
        h = hashlib.sha256(salt.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
        h.update(b.tobytes())
        out.append(h.hexdigest())
    return out


class OracleBackend:
    """Ground truth from god's-eye information, optionally a noisy simulated teacher (B-Pref).

    Keyword Args:
        rule: the preference rule's margins (its tie margins are B-Pref's "equal" teacher).
        mistake_rate: probability of flipping a decided label (B-Pref "mistake").
        skip_threshold: abstain when neither segment succeeds and both have
            progress below this (B-Pref "skip": the teacher skips uninformative queries).
        myopic_fraction: judge only the last fraction of each segment (B-Pref "myopic").
        seed: seed of the mistakes; a pair's mistake is drawn from its hash, so
            relabelling the same pair gives the same answer.
    """

    def __init__(self, *, rule: PreferenceRule = PreferenceRule(), mistake_rate: float = 0.0,
                 skip_threshold: float = 0.0, myopic_fraction: float = 1.0, seed: int = 0) -> None:
        if not 0.0 <= mistake_rate <= 1.0 or not 0.0 < myopic_fraction <= 1.0 or skip_threshold < 0:
            raise ValueError("need 0 <= mistake_rate <= 1, 0 < myopic_fraction <= 1 and skip_threshold >= 0")
        self.rule, self.mistake_rate = rule, mistake_rate
        self.skip_threshold, self.myopic_fraction, self.seed = skip_threshold, myopic_fraction, seed
        self.name = (f"oracle(mistake={mistake_rate},skip={skip_threshold},myopic={myopic_fraction},"
                     f"time_margin={rule.time_margin},progress_margin={rule.progress_margin},seed={seed})")

    reads_frames = False
    """It judges from the god's-eye keys alone: the segments need no frames."""

    def label(self, pairs: TensorDictBase, hashes: Sequence[str], segment_keys: tuple, pixels_key) -> list[Label]:
        out = []
        for i, h in enumerate(hashes):
            segs = [pairs.get(segment_keys[0])[i], pairs.get(segment_keys[1])[i]]
            t = segs[0].shape[0]
            start = t - max(1, int(round(self.myopic_fraction * t)))
            o0, o1 = (segment_outcome(s, start, t) for s in segs)
            if not (o0.success or o1.success) and max(o0.progress, o1.progress) < self.skip_threshold:
                out.append(Label(ABSTAIN, "skipped: both segments below the skip threshold"))
                continue
            pref = compare_outcomes(o0, o1, self.rule).preference
            rng = random.Random(f"{self.seed}:{h}")
            if pref != 0.5 and rng.random() < self.mistake_rate:
                pref = 1.0 - pref
            out.append(Label(pref, None))
        return out


class ReturnBackend:
    """PEBBLE's scripted teacher (Lee et al. 2021; B-Pref): the segment whose summed true reward
    (``("next", "env_reward")`` over its steps) is larger is preferred; equal sums (within ``equal_margin``) are
    a tie. Unlike the dataset's rule (:class:`OracleBackend`: success, then its time, then late progress), every
    step of the segment counts, which is what a reward summed over the segment (the Bradley-Terry model) can
    match exactly.

    Keyword Args:
        equal_margin: sums closer than this are a tie (B-Pref's "equal" teacher; 0: only exact ties).
        mistake_rate: probability of flipping a decided label (B-Pref "mistake"), drawn from the pair's hash.
        seed: seed of the mistakes.
        temperature: give the Bradley-Terry probability ``sigmoid((R1 - R0) / temperature)`` as a soft label
            instead of the hard verdict (the expectation of B-Pref's stochastic teacher with ``beta = 1 /
            temperature``). A hard verdict fixes the reward only up to a monotone map of the sums, which a fit
            bounded by tanh compresses near the task's top; the probability also says by how much a segment is
            better, so the fit recovers the true reward's shape, at ``1 / temperature`` of its scale (measured on
            door-close replays), though a policy learnt worse from it on reach (the experiment record's E58-E59).
            None: hard.
    """

    reads_frames = False
    """It judges from the stored rewards alone: the segments need no frames."""

    def __init__(self, *, equal_margin: float = 0.0, mistake_rate: float = 0.0, seed: int = 0,
                 temperature: float | None = None) -> None:
        if equal_margin < 0 or not 0.0 <= mistake_rate <= 1.0:
            raise ValueError("need equal_margin >= 0 and 0 <= mistake_rate <= 1")
        if temperature is not None and not temperature > 0:
            raise ValueError(f"the return teacher's temperature must be > 0 (or None: hard labels), got {temperature}")
        self.equal_margin, self.mistake_rate, self.seed = equal_margin, mistake_rate, seed
        self.temperature = None if temperature is None else float(temperature)
        soft = "" if temperature is None else f",temperature={self.temperature}"
        self.name = f"return(equal={equal_margin},mistake={mistake_rate},seed={seed}{soft})"

    def label(self, pairs: TensorDictBase, hashes: Sequence[str], segment_keys: tuple, pixels_key) -> list[Label]:
        for k in segment_keys:
            if (k, "next", "env_reward") not in pairs.keys(True):
                raise KeyError(f"the return teacher sums each segment's true reward, ({k!r}, 'next', 'env_reward'), "
                               "which the pairs lack: draw them from a replay of a Meta-World env "
                               "(make_metaworld_env writes env_reward) or use OracleBackend")
        r0, r1 = (pairs.get((k, "next", "env_reward")).reshape(len(hashes), -1).float().sum(1) for k in segment_keys)
        out = []
        for i, h in enumerate(hashes):
            diff = float(r1[i] - r0[i])
            if abs(diff) <= self.equal_margin:
                pref = 0.5
            elif self.temperature is None:
                pref = float(diff > 0)
            else:  # a sigmoid that does not overflow for a large |diff| / temperature
                z = diff / self.temperature
                pref = 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))
            if pref != 0.5 and random.Random(f"{self.seed}:{h}").random() < self.mistake_rate:
                pref = 1.0 - pref
            out.append(Label(pref, None))
        return out


class RemoteBackend:
    """An OpenAI-compatible multimodal chat endpoint as the critic (``POST {base_url}/chat/completions``).

    Each pair becomes one chat request: the task question and output
    instruction of the dataset's templates, then "Trajectory 1:" and its frames,
    "Trajectory 2:" and its frames, as ``image_url`` parts with PNG data URLs.
    The verdict is read from the reply with :func:`rlaif.data.templates.parse_verdict`;
    an unparsable reply, a malformed response, or a request still failing
    after the retries is an abstention (with the reason in ``text``).

    Args:
        base_url: e.g. ``"http://127.0.0.1:8000/v1"``.
        model: the served model's name.

    Keyword Args:
        task: task name for the question (or a ``task`` non-tensor entry per pair).
        api_key: sent as a bearer token when given (default: ``$OPENAI_API_KEY`` if set).
        timeout: seconds per request.
        max_retries: retries after a timeout, connection error or HTTP 429/5xx.
        backoff: first retry delay in seconds, doubled each retry.
        concurrency: requests in flight at once.
        num_frames: frames per segment sent (evenly spaced); ``None`` = all.
        max_tokens, temperature: generation settings.
    """

    def __init__(self, base_url: str, model: str, *, task: str | None = None, api_key: str | None = None,
                 timeout: float = 60.0, max_retries: int = 3, backoff: float = 1.0, concurrency: int = 4,
                 num_frames: int | None = 8, max_tokens: int = 512, temperature: float = 0.0) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"base_url must start with http:// or https://, got {base_url!r}")
        if concurrency < 1 or max_retries < 0 or timeout <= 0:
            raise ValueError("need concurrency >= 1, max_retries >= 0 and timeout > 0")
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model, self.task = model, task
        self.api_key = api_key if api_key is not None else os.environ.get("OPENAI_API_KEY")
        self.timeout, self.max_retries, self.backoff = timeout, max_retries, backoff
        self.concurrency, self.num_frames = concurrency, num_frames
        self.max_tokens, self.temperature = max_tokens, temperature
        self.name = f"remote({model}@{base_url},frames={num_frames})"

    @staticmethod
    def _png(frame: np.ndarray) -> str:
        import cv2

        ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(frame.transpose(1, 2, 0)), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError("OpenCV could not encode a frame as PNG")
        return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()

    def _messages(self, frames0: np.ndarray, frames1: np.ndarray, task: str) -> list[dict]:
        goal = get_task(task).goal
        content: list[dict] = [{"type": "text", "text": QUESTIONS[0].format(goal=goal) + "\n" + INSTRUCTIONS[0]}]
        for k, frames in ((1, frames0), (2, frames1)):
            if self.num_frames is not None and len(frames) > self.num_frames:
                frames = frames[np.linspace(0, len(frames) - 1, self.num_frames).round().astype(int)]
            content.append({"type": "text", "text": f"Trajectory {k}:"})
            content += [{"type": "image_url", "image_url": {"url": self._png(f)}} for f in frames]
        return [{"role": "user", "content": content}]

    def _request(self, messages: list[dict]) -> Label:
        body = json.dumps({"model": self.model, "messages": messages, "max_tokens": self.max_tokens,
                           "temperature": self.temperature}).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        delay, last_error = self.backoff, "no attempt"
        for attempt in range(self.max_retries + 1):
            if attempt:
                time.sleep(delay)
                delay *= 2
            try:
                req = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    raw = resp.read()
            except urllib.error.HTTPError as exc:
                last_error = f"HTTP {exc.code}"
                if exc.code == 429 or exc.code >= 500:
                    continue
                return Label(ABSTAIN, f"abstained: {last_error} from {self.url}")
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as exc:
                last_error = f"{type(exc).__name__}: {getattr(exc, 'reason', exc)}"
                continue
            try:
                text = json.loads(raw)["choices"][0]["message"]["content"]
                if not isinstance(text, str):
                    raise TypeError("content is not a string")
            except (ValueError, KeyError, IndexError, TypeError) as exc:
                return Label(ABSTAIN, f"abstained: malformed response ({type(exc).__name__}: {exc})")
            verdict = parse_verdict(text)
            return Label(ABSTAIN if verdict is None else verdict_to_preference(verdict), text)
        return Label(ABSTAIN, f"abstained: {last_error} after {self.max_retries + 1} attempts")

    def label(self, pairs: TensorDictBase, hashes: Sequence[str], segment_keys: tuple, pixels_key) -> list[Label]:
        f0 = pairs.get((segment_keys[0], pixels_key)).cpu().numpy()
        f1 = pairs.get((segment_keys[1], pixels_key)).cpu().numpy()
        tasks = pairs.get("task", None) if "task" in pairs.keys() else None
        if tasks is None and self.task is None:
            raise ValueError("RemoteBackend needs the task: pass task=... or put a 'task' entry in the pair batch")
        task_list = [self.task] * len(hashes) if tasks is None else (tasks.tolist() if hasattr(tasks, "tolist")
                                                                      else [tasks] * len(hashes))
        with ThreadPoolExecutor(self.concurrency) as pool:
            return list(pool.map(lambda i: self._request(self._messages(f0[i], f1[i], task_list[i])),
                                 range(len(hashes))))


class LabelCache:
    """Append-only JSON-lines cache of labels by pair hash (safe to kill at any point)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._labels: dict[str, Label] = {}
        self._lock = threading.Lock()
        if self.path.exists():
            raw = self.path.read_bytes()
            if raw and not raw.endswith(b"\n"):  # a line cut by a kill: drop it so appends start clean
                with open(self.path, "r+b") as f:
                    f.truncate(raw.rfind(b"\n") + 1)
            with open(self.path) as f:
                for line in f:
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut by a kill: that pair is labelled again
                    if not isinstance(row, dict) or "hash" not in row or "preference" not in row:
                        raise ValueError(f"{self.path} is not a label cache: a line lacks 'hash' and 'preference' "
                                         f"({line.strip()[:80]!r}); point cache= at a new file or at one "
                                         "CriticLabeller wrote")
                    pref = ABSTAIN if row["preference"] is None else float(row["preference"])
                    self._labels[row["hash"]] = Label(pref, row.get("text"))

    def __contains__(self, h: str) -> bool:
        return h in self._labels

    def __len__(self) -> int:
        return len(self._labels)

    def get(self, h: str) -> Label:
        return self._labels[h]

    def add(self, items: Sequence[tuple[str, Label]]) -> None:
        with self._lock, open(self.path, "a") as f:
            for h, lab in items:
                pref = None if lab.abstained else lab.preference
                f.write(json.dumps({"hash": h, "preference": pref, "text": lab.text}) + "\n")
                self._labels[h] = lab
            f.flush()
            os.fsync(f.fileno())


class CriticLabeller(Transform):
    """Label segment pairs with a critic backend; a TensorDict module and a replay-buffer transform.

    Args:
        backend: :class:`OracleBackend`, :class:`RemoteBackend` or any object with
            ``name`` and ``label(pairs, hashes, segment_keys, pixels_key) -> list[Label]``.

    Keyword Args:
        cache: JSON-lines label cache file (``None``: no cache).
        segment_keys: the two segment sub-TensorDicts.
        pixels_key: the per-step entry of each segment that identifies a pair (hashed for the cache and the
            mistakes) and that a critic reads: the frames; for a backend that reads no frames (the oracles), any
            per-step key the segments have, e.g. ``"observation"``.
        preference_key: where the label is written.
        batch_size: pairs sent to the backend per call.

    Examples:
        >>> labeller = CriticLabeller(OracleBackend(), cache="labels.jsonl")   # doctest: +SKIP
        >>> pairs = labeller(pairs)                                            # doctest: +SKIP
        >>> pairs["preference"], pairs["abstained"], pairs["critic"]           # doctest: +SKIP
    """

    def __init__(self, backend, *, cache: str | os.PathLike | None = None,
                 segment_keys: tuple = ("segment_0", "segment_1"), pixels_key="pixels",
                 preference_key="preference", batch_size: int = 64) -> None:
        super().__init__(in_keys=[(segment_keys[0], pixels_key), (segment_keys[1], pixels_key)],
                         out_keys=[preference_key, "abstained"])
        self.backend = backend
        self.cache = LabelCache(cache) if cache is not None else None
        self.segment_keys, self.pixels_key = segment_keys, pixels_key
        self.preference_key, self.batch_size = preference_key, batch_size
        self.backend_calls = 0  # pairs actually sent to the backend

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = tuple(self.in_keys)
        missing = [k for k in keys if k not in tensordict.keys(True)]
        if missing:
            raise KeyError(f"CriticLabeller identifies each pair by its segments' {self.pixels_key!r} entries, but "
                           f"the batch has no {missing}; it has {sorted(map(str, tensordict.keys(True, True)))}. Pass "
                           "pixels_key=<a per-step key of the segments> (a backend that reads no frames, as the "
                           "oracles, can be given pixels_key='observation')")
        hashes = pair_hashes(tensordict, keys, self.backend.name)
        labels: dict[int, Label] = {}
        todo, first = [], {}  # a pair drawn twice in one call is asked once
        for i, h in enumerate(hashes):
            if self.cache is not None and h in self.cache:
                labels[i] = self.cache.get(h)
            elif h not in first:
                first[h] = i
                todo.append(i)
        for start in range(0, len(todo), self.batch_size):
            idx = todo[start:start + self.batch_size]
            sub = tensordict[torch.tensor(idx)]
            answers = self.backend.label(sub, [hashes[i] for i in idx], tuple(self.segment_keys), self.pixels_key)
            self.backend_calls += len(idx)
            if self.cache is not None:
                self.cache.add([(hashes[i], a) for i, a in zip(idx, answers)])
            labels.update(zip(idx, answers))
        ordered = [labels[i] if i in labels else labels[first[h]] for i, h in enumerate(hashes)]
        tensordict.set(self.preference_key, torch.tensor([lab.preference for lab in ordered], dtype=torch.float32))
        tensordict.set("abstained", torch.tensor([lab.abstained for lab in ordered], dtype=torch.bool))
        tensordict.set_non_tensor("critic", self.backend.name)
        tensordict.set("pair_hash", NonTensorStack.from_list(hashes))
        tensordict.set("critic_text", NonTensorStack.from_list([lab.text or "" for lab in ordered]))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def _step(self, tensordict, next_tensordict):
        raise RuntimeError("CriticLabeller labels pairs of segments; it is not an environment transform")


TEACHERS = ("oracle", "criticgpt", "remote")
ORACLE_RULES = ("dataset", "return")
"""The oracle teacher's rules: the dataset's (:class:`OracleBackend`) or PEBBLE's segment return
(:class:`ReturnBackend`)."""


def make_teacher(kind: str, *, task: str, cache: str | os.PathLike | None = None, seed: int = 0,
                 mistake_rate: float = 0.0, skip_threshold: float = 0.0, myopic_fraction: float = 1.0,
                 critic_run: str | None = None, critic_checkpoint: str = "frac_1", critic_device: str = "cpu",
                 critic_verdict: str = "generate", critic_swap: bool = False, endpoint: str | None = None,
                 remote_model: str | None = None, batch_size: int = 64,
                 oracle_margin: float | None = None, oracle_rule: str = "dataset",
                 oracle_temperature: float | None = None, pixels_key="pixels") -> CriticLabeller:
    """The :class:`CriticLabeller` of a recipe's ``--critic`` / ``--teacher`` choice, with its label cache.

    ``oracle``: :class:`OracleBackend` with B-Pref's noise modes and, with ``oracle_margin``, the rule's tie
    margins (both; ``None`` keeps the dataset's rule, 0 decides every pair that differs at all, as PEBBLE's
    scripted teacher's ties); with ``oracle_rule="return"`` :class:`ReturnBackend`, PEBBLE's scripted teacher
    (the larger summed true reward; ``oracle_margin`` its tie margin, ``mistake_rate`` its noise,
    ``oracle_temperature`` its soft labels);
    ``criticgpt``: a ``rlaif finetune`` run
    (:class:`~rlaif.critic.backend.CriticGPTBackend`, batched); ``remote``: an OpenAI-compatible endpoint.
    """
    if oracle_rule not in ORACLE_RULES:
        raise ValueError(f"oracle_rule must be one of {', '.join(ORACLE_RULES)}, got {oracle_rule!r}")
    if kind == "oracle" and oracle_rule == "return":
        backend = ReturnBackend(equal_margin=oracle_margin or 0.0, mistake_rate=mistake_rate, seed=seed,
                                temperature=oracle_temperature)
    elif kind == "oracle":
        rule = PreferenceRule() if oracle_margin is None else PreferenceRule(time_margin=oracle_margin,
                                                                             progress_margin=oracle_margin)
        backend = OracleBackend(rule=rule, mistake_rate=mistake_rate, skip_threshold=skip_threshold,
                                myopic_fraction=myopic_fraction, seed=seed)
    elif kind == "criticgpt":
        if not critic_run:
            raise ValueError("the criticgpt teacher needs a `rlaif finetune` run directory (--critic-run DIR)")
        from rlaif.critic.backend import CriticGPTBackend

        backend = CriticGPTBackend.from_run(critic_run, checkpoint=critic_checkpoint, task=task, device=critic_device,
                                            verdict=critic_verdict, swap=critic_swap)
    elif kind == "remote":
        if not (endpoint and remote_model):
            raise ValueError("the remote teacher needs --endpoint URL and --remote-model NAME")
        backend = RemoteBackend(endpoint, remote_model, task=task)
    else:
        raise ValueError(f"the teacher must be one of {', '.join(TEACHERS)}, got {kind!r}")
    return CriticLabeller(backend, cache=cache, batch_size=batch_size, pixels_key=pixels_key)
