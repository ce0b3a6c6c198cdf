import json
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch
from tensordict import TensorDict

from rlaif.data import PreferenceRule
from rlaif.reward.labeller import CriticLabeller, LabelCache, OracleBackend, RemoteBackend


def _segment(n, t, success_at=None, reward=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    success = torch.zeros(n, t, 1, dtype=torch.bool)
    if success_at is not None:
        success[:, success_at - 1:] = True
    info = {k: torch.zeros(n, t, 1) for k in ("obj_to_target", "grasp_success", "near_object")}
    return TensorDict({"pixels": torch.randint(0, 255, (n, t, 3, 8, 8), dtype=torch.uint8, generator=g),
                       "next": {"success": success, "env_reward": torch.full((n, t, 1), reward), "info": info}},
                      [n, t])


def _pairs(n=6, seed=0):
    # segment_1 succeeds, segment_0 does not: the ground truth is 1.0 everywhere
    return TensorDict({"segment_0": _segment(n, 10, None, 1.0, seed), "segment_1": _segment(n, 10, 4, 5.0, seed + 1)},
                      [n])


def test_oracle_labels_and_provenance():
    out = CriticLabeller(OracleBackend())(_pairs())
    assert torch.equal(out["preference"], torch.ones(6)) and not out["abstained"].any()
    assert out["critic"].startswith("oracle(") and len(set(out["pair_hash"].tolist())) == 6


def test_oracle_teacher_imperfections():
    flipped = CriticLabeller(OracleBackend(mistake_rate=1.0))(_pairs())
    assert torch.equal(flipped["preference"], torch.zeros(6))
    some = CriticLabeller(OracleBackend(mistake_rate=0.5, seed=3))(_pairs(n=40))["preference"]
    assert 0 < some.sum() < 40
    fails = TensorDict({"segment_0": _segment(4, 10, None, 0.5), "segment_1": _segment(4, 10, None, 1.0, 1)}, [4])
    skipped = CriticLabeller(OracleBackend(skip_threshold=0.5))(fails)
    assert skipped["abstained"].all() and torch.isnan(skipped["preference"]).all()
    equal = CriticLabeller(OracleBackend(rule=PreferenceRule(progress_margin=0.2)))(fails)
    assert torch.equal(equal["preference"], torch.full((4,), 0.5))  # within B-Pref's "equal" margin
    # myopic: only the last 30% is judged; segment_1 succeeded early, so both look successful from step 1
    myopic = CriticLabeller(OracleBackend(myopic_fraction=0.3))(
        TensorDict({"segment_0": _segment(2, 10, 8, 1.0), "segment_1": _segment(2, 10, 2, 1.0, 1)}, [2]))
    full = CriticLabeller(OracleBackend())(
        TensorDict({"segment_0": _segment(2, 10, 8, 1.0), "segment_1": _segment(2, 10, 2, 1.0, 1)}, [2]))
    assert torch.equal(full["preference"], torch.ones(2)) and not torch.equal(myopic["preference"], full["preference"])


def test_cache_avoids_relabelling_and_survives_a_cut_line(tmp_path):
    cache = tmp_path / "labels.jsonl"
    first = CriticLabeller(OracleBackend(), cache=cache)
    first(_pairs(n=4))
    assert first.backend_calls == 4
    with open(cache, "a") as f:
        f.write('{"hash": "abc", "pref')  # what a kill in the middle of a write leaves
    again = CriticLabeller(OracleBackend(), cache=cache)
    out = again(_pairs(n=6))  # the first 4 are cached, 2 are new
    assert again.backend_calls == 2 and torch.equal(out["preference"], torch.ones(6))
    assert len(LabelCache(cache)) == 6
    other = CriticLabeller(OracleBackend(mistake_rate=1.0), cache=cache)  # another backend: another key
    assert torch.equal(other(_pairs(n=4))["preference"], torch.zeros(4)) and other.backend_calls == 4


# ------------------------------------------------------------ remote backend
class _Handler(BaseHTTPRequestHandler):
    replies: list = []
    seen: list = []

    def log_message(self, *args):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        _Handler.seen.append(body)
        kind = _Handler.replies.pop(0) if _Handler.replies else "answer2"
        if kind == "slow":
            time.sleep(1.0)
            kind = "answer2"
        if kind == "500":
            self.send_response(500)
            self.end_headers()
            return
        if kind == "garbage":
            payload = b"<html>not json"
        else:
            text = {"answer2": "Trajectory 2 succeeds.\nAnswer: 2", "answer1": "answer : 1",
                    "rambling": "Both look fine to me."}[kind]
            payload = json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)


class _QuietServer(ThreadingHTTPServer):
    def handle_error(self, request, client_address):
        pass  # a client that timed out closes its socket before the slow reply: expected here


@pytest.fixture
def server():
    httpd = _QuietServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    _Handler.replies, _Handler.seen = [], []
    yield f"http://127.0.0.1:{httpd.server_address[1]}/v1"
    httpd.shutdown()
    httpd.server_close()


def test_remote_backend_labels_through_a_real_server(server):
    backend = RemoteBackend(server, "critic-test", task="reach", timeout=5, concurrency=2, num_frames=3)
    out = CriticLabeller(backend)(_pairs(n=3))
    assert torch.equal(out["preference"], torch.ones(3))
    assert out["critic_text"].tolist()[0].endswith("Answer: 2")
    body = _Handler.seen[0]
    parts = body["messages"][0]["content"]
    assert body["model"] == "critic-test" and "reach a goal position" in parts[0]["text"]
    images = [p for p in parts if p["type"] == "image_url"]
    assert len(images) == 6 and images[0]["image_url"]["url"].startswith("data:image/png;base64,")


def test_remote_backend_retries_then_abstains(server):
    backend = RemoteBackend(server, "m", task="reach", timeout=0.3, max_retries=1, backoff=0.01, concurrency=1)
    _Handler.replies = ["500", "answer1",          # pair 0: retried after a 500, then answered
                        "slow", "slow",            # pair 1: times out twice -> abstains
                        "garbage",                 # pair 2: malformed response -> abstains
                        "rambling"]                # pair 3: no verdict -> abstains
    out = CriticLabeller(backend)(_pairs(n=4))
    pref = out["preference"].tolist()
    assert pref[0] == 0.0
    assert all(math.isnan(p) for p in pref[1:]) and out["abstained"].tolist() == [False, True, True, True]
    texts = out["critic_text"].tolist()
    assert "after 2 attempts" in texts[1] and "malformed response" in texts[2] and texts[3] == "Both look fine to me."


def test_remote_backend_bad_configuration():
    with pytest.raises(ValueError, match="http"):
        RemoteBackend("localhost:8000", "m")
    with pytest.raises(ValueError, match="needs the task"):
        CriticLabeller(RemoteBackend("http://127.0.0.1:9/v1", "m"))(_pairs(n=1))


def test_oracle_margin_zero_decides_the_pairs_the_dataset_rule_calls_comparable():
    from rlaif.reward import make_teacher

    # both fail, progress 0.05 vs 0.06 (late reward / 10): within the rule's 0.1 margin
    close = TensorDict({"segment_0": _segment(3, 10, None, 0.5), "segment_1": _segment(3, 10, None, 0.6, 1)}, [3])
    rule = make_teacher("oracle", task="reach")(close.clone())  # the labeller writes into its input
    pebble = make_teacher("oracle", task="reach", oracle_margin=0.0)(close.clone())
    assert rule["preference"].tolist() == [0.5] * 3
    assert pebble["preference"].tolist() == [1.0] * 3 and "progress_margin=0.0" in pebble["critic"]


def test_pairs_without_the_hashed_key_or_the_true_reward_say_what_to_pass(tmp_path):
    from rlaif.reward.labeller import ReturnBackend

    states = _pairs(n=3).exclude(("segment_0", "pixels"), ("segment_1", "pixels"))
    with pytest.raises(KeyError, match=r"identifies each pair by its segments.*batch has no.*segment_0.*pixels_key="):
        CriticLabeller(OracleBackend())(states.clone())
    for s in ("segment_0", "segment_1"):
        states.set((s, "observation"), torch.randn(3, 10, 39))
    out = CriticLabeller(OracleBackend(), pixels_key="observation")(states.clone())
    assert torch.equal(out["preference"], torch.ones(3))
    no_reward = states.exclude(("segment_0", "next", "env_reward"))
    with pytest.raises(KeyError, match=r"sums each segment.s true reward.*env_reward.*OracleBackend"):
        CriticLabeller(ReturnBackend(), pixels_key="observation")(no_reward)
    other = tmp_path / "other.jsonl"
    other.write_text(json.dumps({"id": 1, "score": 0.3}) + "\n")
    with pytest.raises(ValueError, match=r"other.jsonl is not a label cache: a line lacks 'hash'"):
        CriticLabeller(OracleBackend(), cache=other)
