"""The LLM labeler against real HTTP servers on loopback that speak the OpenAI and Anthropic APIs, and against
SmolLM2 in its worker process (killed by real signals mid-request)."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from collector import Dataset
from collector.format.stages import labels_from_boundaries
from collector.record.synthetic import make_episode
from labeler.backends import BackendConfig, make_backend, price_of
from labeler.llm import CACHE_DIR, ExamplePicker, LLMConfig, label_dataset, make_prompt
from labeler.prompt import PromptConfig
from labeler.rules import label_dataset as rule_label_dataset
from labeler.rules import rule_labels
from labeler.store import load_target
from labeler_testkit import POURING, ids


class FakeServer:
    """Answers each POST with the next scripted reply (the last one repeats); records every request body."""

    def __init__(self, render):
        self.replies, self.requests, self.render = [], [], render
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "body": body, "key": self.headers.get("Authorization")
                                        or self.headers.get("x-api-key")})
                reply = server.replies[min(len(server.requests), len(server.replies)) - 1]
                if reply.get("close"):
                    self.close_connection = True
                    self.connection.shutdown(2)   # drop the connection without an answer
                    return
                if reply.get("sleep"):
                    time.sleep(reply["sleep"])
                data = json.dumps(server.render(reply, body)).encode()
                self.send_response(reply.get("status", 200))
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


def openai_shape(reply, body):
    return {"id": "chatcmpl-1", "object": "chat.completion", "created": 0, "model": body["model"],
            "choices": [{"index": 0, "finish_reason": "stop",
                         "message": {"role": "assistant", "content": reply.get("content"),
                                     "refusal": reply.get("refusal")}}],
            "usage": {"prompt_tokens": 120, "completion_tokens": 9, "total_tokens": 129}}


def anthropic_shape(reply, body):
    content = ([{"type": "tool_use", "id": "toolu_01", "name": "stage_boundaries", "input": reply["input"]}]
               if "input" in reply else [{"type": "text", "text": reply.get("text", "I cannot help with that.")}])
    return {"id": "msg_01", "type": "message", "role": "assistant", "model": body["model"], "content": content,
            "stop_reason": "tool_use" if "input" in reply else "end_turn", "stop_sequence": None,
            "usage": {"input_tokens": 200, "output_tokens": 12}}


@pytest.fixture
def openai_server():
    s = FakeServer(openai_shape)
    yield s
    s.close()


@pytest.fixture
def labelled(dataset):
    rule_label_dataset(dataset)
    return dataset


def right_items(ds, episode_id, compress=True):
    """The run (or step) indices of the rule boundaries: the answer a perfect model gives."""
    target = load_target(ds, ds.catalog.episode(episode_id))
    prompt = make_prompt(target, ExamplePicker(ds)(target), PromptConfig(compress=compress))
    bounds = rule_labels(target.spec, target.actions).boundaries
    return [int(np.searchsorted(prompt.choices, b)) for b in bounds], prompt


def run_openai(ds, server, retries=2, timeout=5.0, episode="pour-1", **kw):
    cfg = BackendConfig("openai", "gpt-4o-mini", f"http://127.0.0.1:{server.port}/v1", timeout_s=timeout)
    return label_dataset(ds, cfg, LLMConfig(retries=retries, jobs=2, **kw), episodes=[episode])


def assert_catalog_valid(ds):
    for rev in ds.catalog.revisions(source="llm"):
        row = ds.catalog.episode(rev.episode_id)
        assert len(rev.labels) == row.n_steps
        assert np.all(np.diff(rev.labels) >= 0) and rev.labels[0] >= 0 and rev.labels[-1] < row.num_stages


def test_correct_answer_is_expanded_and_stored_with_usage(labelled, openai_server, monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test-secret-123")
    items, prompt = right_items(labelled, "pour-1")
    openai_server.replies = [{"content": json.dumps({"boundaries": items})}]
    s = run_openai(labelled, openai_server)
    assert s["stored"] == 1 and not s["fallback"] and s["calls"] == 1
    rev = labelled.catalog.newest("pour-1", "llm")
    assert rev.labels == labelled.catalog.newest("pour-1", "rule").labels
    assert rev.author == "llm:openai:gpt-4o-mini" and rev.info["fallback"] is False
    assert rev.info["usage"]["prompt_tokens"] == 120 and rev.info["cost_usd"] > 0 and rev.info["price_known"]
    req = openai_server.requests[0]
    assert req["path"] == "/v1/chat/completions"
    assert req["body"]["response_format"]["type"] == "json_object"     # what llama.cpp's server accepts
    assert req["body"]["response_format"]["schema"]["properties"]["boundaries"]["maxItems"] == 3
    assert req["body"]["messages"] == prompt.messages
    assert "sk-test-secret-123" not in json.dumps(rev.info)   # the key travels in the header only
    assert req["key"] == "Bearer sk-test-secret-123"


def test_off_by_one_is_valid_and_kept(labelled, openai_server):
    items, prompt = right_items(labelled, "pour-0")
    shifted = [i + 1 for i in items]
    openai_server.replies = [{"content": json.dumps({"boundaries": shifted})}]
    run_openai(labelled, openai_server, episode="pour-0")
    rev = labelled.catalog.newest("pour-0", "llm")
    assert rev.info["fallback"] is False and rev.info["answer"] == shifted
    assert rev.labels == labels_from_boundaries([int(prompt.choices[i]) for i in shifted], prompt.n_steps).tolist()
    assert rev.labels != labelled.catalog.newest("pour-0", "rule").labels


def test_malformed_json_is_retried_with_the_error(labelled, openai_server):
    items, _ = right_items(labelled, "pour-1")
    openai_server.replies = [{"content": '{"boundaries": [1, 2'}, {"content": json.dumps({"boundaries": items})}]
    run_openai(labelled, openai_server)
    rev = labelled.catalog.newest("pour-1", "llm")
    assert rev.info["fallback"] is False and rev.info["attempts"] == 2
    assert "not valid JSON" in rev.info["errors"][0]
    second = openai_server.requests[1]["body"]["messages"]
    assert second[-2] == {"role": "assistant", "content": '{"boundaries": [1, 2'}
    assert "not valid JSON" in second[-1]["content"]


@pytest.mark.parametrize("reply, error", [
    ({"content": json.dumps({"boundaries": [1, 2]})}, "expected 3 boundaries, got 2"),
    ({"content": json.dumps({"boundaries": [3, 2, 1]})}, "strictly increasing"),
    ({"content": json.dumps({"boundaries": [1, 2, 99]})}, "outside"),
    ({"content": None, "refusal": "I'm sorry, I can't help with that."}, "no answer"),
])
def test_invalid_answers_end_in_a_flagged_rule_fallback(labelled, openai_server, reply, error):
    openai_server.replies = [reply]
    s = run_openai(labelled, openai_server, retries=2)
    assert len(openai_server.requests) == 3 and len(s["fallback"]) == 1
    rev = labelled.catalog.newest("pour-1", "llm")
    assert rev.info["fallback"] is True and rev.info["fallback_rules"] == "paper"
    assert len(rev.info["errors"]) == 3 and error in rev.info["errors"][0]
    assert rev.labels == labelled.catalog.newest("pour-1", "rule").labels
    assert_catalog_valid(labelled)


@pytest.mark.parametrize("reply, error", [({"close": True}, "connection failed"), ({"sleep": 1.5}, "no answer within")])
def test_no_answer_at_all_ends_in_a_flagged_fallback(labelled, openai_server, reply, error):
    openai_server.replies = [reply]
    run_openai(labelled, openai_server, retries=1, timeout=0.5)
    rev = labelled.catalog.newest("pour-1", "llm")
    assert rev.info["fallback"] is True and all(error in e for e in rev.info["errors"])
    assert not (labelled.root / CACHE_DIR).exists() or not list((labelled.root / CACHE_DIR).glob("*.json"))


def test_second_run_is_served_from_the_cache(labelled, openai_server):
    items, _ = right_items(labelled, "pour-1")
    openai_server.replies = [{"content": json.dumps({"boundaries": items})}]
    run_openai(labelled, openai_server)
    assert len(openai_server.requests) == 1
    s = run_openai(labelled, openai_server)
    assert len(openai_server.requests) == 1, "the server was asked again"
    assert s["cached_calls"] == 1 and s["calls"] == 0 and s["unchanged"] == 1 and s["cost_usd"] == 0
    assert len(list((labelled.root / CACHE_DIR).glob("*.json"))) == 1
    run_openai(labelled, openai_server, use_cache=False)
    assert len(openai_server.requests) == 2


def test_whole_dataset_in_parallel_uncompressed(labelled, openai_server):
    """Every episode labelled concurrently; the uncompressed prompt asks for step indices."""
    answers = {}
    for e in ("pour-0", "pour-1", "pour-2"):
        items, prompt = right_items(labelled, e, compress=False)
        answers[prompt.messages[1]["content"]] = items
    server = FakeServer(lambda reply, body: openai_shape(
        {"content": json.dumps({"boundaries": answers[body["messages"][1]["content"]]})}, body))
    server.replies = [{}]
    try:
        cfg = BackendConfig("openai", "local-model", f"http://127.0.0.1:{server.port}/v1")
        s = label_dataset(labelled, cfg, LLMConfig(prompt=PromptConfig(compress=False), jobs=3))
    finally:
        server.close()
    assert s["stored"] == 3 and not s["fallback"] and len(server.requests) == 3
    for e in ("pour-0", "pour-1", "pour-2"):
        rev = labelled.catalog.newest(e, "llm")
        assert rev.labels == labelled.catalog.newest(e, "rule").labels and rev.info["compressed"] is False
        assert rev.info["price_known"] is False and rev.info["cost_usd"] == 0   # unknown model: no price


def test_anthropic_backend_uses_forced_tool_use(labelled, monkeypatch):
    monkeypatch.setenv("ANTHROPIC_API_KEY", "test-anthropic-key")
    items, _ = right_items(labelled, "pour-2")
    server = FakeServer(anthropic_shape)
    server.replies = [{"text": "Sorry."}, {"input": {"boundaries": items}}]
    try:
        cfg = BackendConfig("anthropic", "claude-3-5-sonnet-20241022", f"http://127.0.0.1:{server.port}")
        s = label_dataset(labelled, cfg, LLMConfig(retries=1), episodes=["pour-2"])
    finally:
        server.close()
    assert not s["fallback"]
    body = server.requests[0]["body"]
    assert server.requests[0]["path"] == "/v1/messages" and "test-anthropic-key" in server.requests[0]["key"]
    assert body["tool_choice"] == {"type": "tool", "name": "stage_boundaries"}
    assert body["system"] and all(m["role"] != "system" for m in body["messages"])
    rev = labelled.catalog.newest("pour-2", "llm")
    assert rev.labels == labelled.catalog.newest("pour-2", "rule").labels and rev.info["attempts"] == 2
    assert rev.info["usage"]["prompt_tokens"] == 400
    assert rev.info["cost_usd"] == pytest.approx((400 * 3 + 24 * 15) / 1e6)
    assert price_of("claude-3-5-sonnet-20241022") == (3.0, 15.0)


def test_local_smollm2_end_to_end(labelled):
    pytest.importorskip("llama_cpp", reason="llama-cpp-python is not installed")
    s = label_dataset(labelled, BackendConfig("local"), LLMConfig(jobs=1, retries=1), episodes=["pour-1"])
    rev = labelled.catalog.newest("pour-1", "llm")
    assert rev.author.startswith("llm:local:SmolLM2")
    assert s["calls"] >= 1 and rev.info["usage"]["prompt_tokens"] > 100
    if rev.info["fallback"]:   # a 135M model may fail; then the rules stand in, flagged
        assert rev.labels == labelled.catalog.newest("pour-1", "rule").labels and rev.info["errors"]
    assert_catalog_valid(labelled)


def cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])   # utime + stime


def kill_when_busy(find_pid, signals, armed: threading.Event | None = None, timeout_s: float = 180.0) -> dict:
    """In a thread: wait for a model worker that is computing (its CPU time rises while it loads or holds a
    request; an idle one waits on its pipe), and send it the next of `signals`; each worker is killed at most once.
    With `armed`, only while it is set, and each kill clears it (the caller arms it for the episode it means).
    Returns a dict whose 'pids' lists the workers killed, in order."""
    done = {"pids": []}
    signals = list(signals)

    def watch():
        end = time.monotonic() + timeout_s
        while signals and time.monotonic() < end:
            pid = find_pid()
            try:
                if pid and pid not in done["pids"] and (armed is None or armed.is_set()):
                    t0 = cpu_ticks(pid)
                    time.sleep(0.05)
                    if cpu_ticks(pid) - t0 >= 2 and (armed is None or armed.is_set()):   # 20 ms of CPU in 50
                        os.kill(pid, signals.pop(0))                                         # ms: decoding
                        done["pids"].append(pid)
                        if armed is not None:
                            armed.clear()
                    continue
            except (OSError, ValueError):
                pass
            time.sleep(0.02)
    threading.Thread(target=watch, daemon=True).start()
    return done


CRASHES = (signal.SIGSEGV, signal.SIGABRT, signal.SIGKILL)


def test_local_model_crashes_are_one_episode_fallback_each_and_the_worker_restarts(labelled, pouring):
    """The model process dies by a real signal mid-request on the second, third and fourth of five episodes
    (SIGSEGV, SIGABRT, SIGKILL): each gets the rule labels flagged as a crash fallback naming its signal, a fresh
    worker takes the next, the fifth is labelled by the model, and what was stored stays."""
    pytest.importorskip("llama_cpp", reason="llama-cpp-python is not installed")
    for k in (3, 4):   # two more episodes, so one run meets every signal and a recovery after the last
        make_episode(labelled, pouring, ids(pouring, POURING), episode_id=f"pour-{k}", seed=k,
                     rates={"rgb": 10.0, "tactile": 5.0, "audio": 10.0}, size=(32, 24))
    rule_label_dataset(labelled, episodes=["pour-3", "pour-4"])
    episodes = [f"pour-{k}" for k in range(5)]
    backend = make_backend(BackendConfig("local"))
    landed = []
    # one job: the episodes are asked in order; the watcher is armed for the second, third and fourth episode as the
    # one before lands (so a quick answer never passes a signal on to the next episode)
    killed, armed = {}, threading.Event()

    def on_progress(row, out):
        landed.append((row.id, out))
        if len(landed) == 1:
            killed.update(watcher=kill_when_busy(lambda: backend.worker.pid, CRASHES, armed))
        if len(landed) <= 3:
            armed.set()
        else:
            armed.clear()
    try:
        s = label_dataset(labelled, BackendConfig("local"), LLMConfig(jobs=1, retries=0, use_cache=False),
                          episodes=episodes, backend=backend, on_progress=on_progress)
    finally:
        backend.close()
    assert len(killed["watcher"]["pids"]) == 3, "the watcher did not see three busy workers"
    assert sorted(e for e, _ in landed) == episodes and s["stored"] == 5
    crashed = {e: out.info.get("crashed") for e, out in landed}
    assert crashed[episodes[0]] is None and crashed[episodes[4]] is None
    for e, sig in zip(episodes[1:4], CRASHES):   # a fresh worker may die while it loads: then the message says so
        assert crashed[e] in (f"local model crashed (signal {sig.value}, {sig.name})" + tail
                              for tail in ("", " while loading")), crashed
    assert backend.worker.starts == 4   # restarted for each episode after a crash
    for e in episodes[1:4]:
        rev = labelled.catalog.newest(e, "llm")
        assert rev.info["fallback"] and rev.info["crashed"]
        assert rev.labels == labelled.catalog.newest(e, "rule").labels
    for e in (episodes[0], episodes[4]):   # labelled by the model (an answer, or a fallback after an invalid one)
        r = labelled.catalog.newest(e, "llm")
        assert r is not None and r.info["usage"]["calls"] == 1 and not r.info.get("crashed")
    assert len(labelled.catalog.revisions(source="rule")) == 5   # nothing earlier was lost
    assert_catalog_valid(labelled)


def worker_pid_of(parent: int):
    """The pid of the model worker started by `parent` (a grandchild of this test, found through /proc)."""
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
                if int(stat[1]) == parent and b"labeler.local_worker" in (d / "cmdline").read_bytes():
                    return int(d.name)
            except OSError:
                continue
    return None


def test_cli_reports_a_segfault_as_one_line_and_exits_0(labelled, tmp_path):
    """`msbot label llm --backend local` as a user runs it; its model worker segfaults on one episode."""
    pytest.importorskip("llama_cpp", reason="llama-cpp-python is not installed")
    root = labelled.root
    labelled.close()
    msbot = Path(sys.executable).with_name("msbot")
    proc = subprocess.Popen([str(msbot), "label", "llm", str(root), "--backend", "local", "--jobs", "1",
                             "--retries", "0", "--no-cache"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={k: v for k, v in os.environ.items() if k != "MSBOT_DEBUG"})
    # the first busy moment: loading the model or answering the first episode
    watcher = kill_when_busy(lambda: worker_pid_of(proc.pid), [signal.SIGSEGV])
    out, err = proc.communicate(timeout=300)
    assert watcher["pids"]
    assert proc.returncode == 0, err
    lines = [ln for ln in (out + err).splitlines() if "local model crashed" in ln and "on episode" in ln]
    assert len(lines) == 1 and "signal 11, SIGSEGV" in lines[0], out + err
    assert "Traceback" not in out + err and "Fatal Python error" not in out + err
    with Dataset(root) as ds:
        revs = {e: ds.catalog.newest(e, "llm") for e in ("pour-0", "pour-1", "pour-2")}
    assert all(r is not None for r in revs.values())
    assert sum(bool(r.info.get("crashed")) for r in revs.values()) == 1
