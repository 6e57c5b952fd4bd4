"""`msbot label llm --backend openai --base-url URL` against a real OpenAI-compatible server: llama-cpp-python's own
(`python -m llama_cpp.server`) serving SmolLM2-135M on loopback. Episodes in parallel, tokens and cost in each
revision, the reply cache, and a run killed with SIGKILL mid-way: what it stored stays (catalog and journal replay)
and the next run asks the server only for the rest."""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from collector import Dataset, load_task
from collector.cli import main
from labeler.backends import BackendConfig, OpenAIBackend, smollm2_path
from labeler.llm import CACHE_DIR
from labeler.prompt import parse_answer
from labeler_testkit import SIM_SMALL

pytest.importorskip("llama_cpp.server.app", reason="llama-cpp-python[server] is not installed")
pytest.importorskip("sim", reason="the simulator package is not importable")
from collector.record.scripted import record_scripted  # noqa: E402

MODEL = "smollm2"   # the server serves one model whatever the name asked for
EPISODES = 4
CHAT = re.compile(r'"POST /v1/chat/completions HTTP/1\.1" (\d+)')

# `python -m llama_cpp.server`, with the weights kept out of llama.cpp's AMX buffers first: its AMX kernel
# segfaults on SmolLM2's Q4_1 weights (labeler/local_worker.py), and the server has no option for that.
LAUNCH = ("import runpy, sys, llama_cpp.llama_cpp as c; from labeler.local_worker import _without_extra_buffer_types;"
          " _without_extra_buffer_types(c); sys.argv[0] = 'llama_cpp.server';"
          " runpy.run_module('llama_cpp.server', run_name='__main__', alter_sys=True)")


class LlamaServer:
    """The server on a free loopback port, its log (uvicorn's access lines among llama.cpp's) in a file. One thread:
    llama.cpp's threads spin while they wait for each other, and on two busy cores two of them ran ten times slower
    than one (0.63 against 0.06 s a token)."""

    def __init__(self, log: Path):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.url, self.log = f"http://127.0.0.1:{port}/v1", log
        self._out = open(log, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", LAUNCH, "--model", str(smollm2_path()), "--host", "127.0.0.1", "--port", str(port),
             "--n_ctx", "4096", "--n_threads", "1", "--verbose", "false"], stdout=self._out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while not self.idle():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"llama_cpp.server did not come up:\n{log.read_text()[-3000:]}")
            time.sleep(0.2)

    def idle(self) -> bool:
        """True once the server answers /v1/models, which waits for the request in flight (one model, one lock)."""
        try:
            with urllib.request.urlopen(f"{self.url}/models", timeout=60) as r:
                return r.status == 200
        except OSError:
            return False

    def chat_requests(self) -> list[int]:
        """The status of every chat completion the server answered, from its access log."""
        return [int(s) for s in CHAT.findall(self.log.read_text(errors="replace"))]

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._out.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = LlamaServer(tmp_path_factory.mktemp("llama-server") / "server.log")
    yield s
    s.close()


@pytest.fixture
def dataset(tmp_path):
    """Short scripted peg-insertion demonstrations from the simulator (peg records fastest)."""
    root = tmp_path / "ds"
    spec = load_task("peg_insertion")
    with Dataset(root, create=True) as ds:
        for seed in range(1, EPISODES + 1):
            record_scripted(ds, spec, spec.resolve_params({}), seed=seed, sim_params=SIM_SMALL)
    return root


def label_args(root, server, *more):
    """One attempt per episode keeps the run short; a long timeout keeps a busy machine from turning a slow answer
    into a retry (the server goes on with a request its client gave up on)."""
    return ["label", "llm", str(root), "--backend", "openai", "--base-url", server.url, "--model", MODEL,
            "--retries", "0", "--timeout", "600", *more]


def summary_of(out: str) -> dict:
    m = re.search(r"llm labels: (\d+) episodes, (\d+) new revisions, (\d+) unchanged, (\d+) rule fallbacks; "
                  r"(\d+) calls \((\d+) cached\)", out)
    assert m, out
    return dict(zip(("episodes", "stored", "unchanged", "fallbacks", "calls", "cached"), map(int, m.groups())))


def llm_revisions(root) -> dict:
    with Dataset(root) as ds:
        return {r.id: ds.catalog.revisions(r.id, "llm") for r in ds.catalog.episodes()}


def test_the_server_takes_a_schema_with_index_bounds(server):
    """What the backend sends a llama.cpp server, with bounds on each index as a tighter schema gives them: accepted,
    and the answer has the count asked for. llama-cpp-python 0.3.38's grammar ignores an integer's minimum and maximum
    (a TODO in its llama_grammar.py), so range checks stay the labeller's; an enum of the allowed values is held."""
    backend = OpenAIBackend(BackendConfig("openai", MODEL, server.url, timeout_s=120, max_tokens=64))
    messages = [{"role": "user", "content": "Give three numbers as JSON."}]
    bounded, listed = {"type": "integer", "minimum": 2, "maximum": 7}, {"enum": [2, 3, 5, 7]}
    for items, allowed in ((bounded, None), (listed, {2, 3, 5, 7})):
        schema = {"type": "object", "additionalProperties": False, "required": ["boundaries"],
                  "properties": {"boundaries": {"type": "array", "minItems": 3, "maxItems": 3, "items": items}}}
        assert backend._response_format(schema) == {"type": "json_object", "schema": schema}
        reply = backend.complete(messages, schema)
        got = parse_answer(reply.text)
        assert len(got) == 3 and reply.prompt_tokens > 0 and reply.completion_tokens > 0, reply.text
        assert allowed is None or set(got) <= allowed, reply.text
    assert set(server.chat_requests()) == {200}


def journal_llm_revisions(root) -> int:
    """Revisions of source llm in the journal's complete lines (read while the labeller writes it)."""
    try:
        data = (root / "journal.jsonl").read_bytes()
    except FileNotFoundError:
        return 0
    n = 0
    for line in data.split(b"\n")[:-1]:
        entry = json.loads(line)
        n += entry.get("op") == "revision" and entry.get("source") == "llm"
    return n


class InFlight:
    """OpenAIBackend.complete, counted: how many requests are open at once."""

    def __init__(self, monkeypatch):
        self.now = self.most = 0
        lock, complete = threading.Lock(), OpenAIBackend.complete

        def counted(backend, messages, schema):
            with lock:
                self.now += 1
                self.most = max(self.most, self.now)
            try:
                return complete(backend, messages, schema)
            finally:
                with lock:
                    self.now -= 1
        monkeypatch.setattr(OpenAIBackend, "complete", counted)


def test_killed_mid_run_then_resumed_in_parallel_then_cached(dataset, server, monkeypatch, capsys):
    """A user's run killed with SIGKILL once it stored an episode; the catalog rebuilt from the journal; the next run,
    two episodes in flight, labels the rest; a third asks nothing."""
    args = label_args(dataset, server, "--price", "1,2")
    msbot = Path(sys.executable).with_name("msbot")
    proc = subprocess.Popen([str(msbot), *args, "--jobs", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while journal_llm_revisions(dataset) < 1:
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)   # the next episode's request is on its way: seconds, against 20 ms here
    proc.wait()
    stored = {e: v for e, v in llm_revisions(dataset).items() if v}
    assert 1 <= len(stored) < EPISODES - 1

    # the journal holds what was stored: a rebuilt catalog has the same revisions
    assert main(["catalog", "rebuild", str(dataset)]) == 0
    rebuilt = llm_revisions(dataset)
    for e, [rev] in stored.items():
        [again] = rebuilt[e]
        assert (again.id, again.labels, again.info) == (rev.id, rev.labels, rev.info)
    assert sum(bool(v) for v in rebuilt.values()) == len(stored)

    # the next run, two episodes at a time, asks the server only for the episodes not stored (one of them may have
    # been answered before the kill, and comes from the cache)
    assert server.idle()   # the request the killed run left in flight is done (its answer went nowhere)
    before = len(server.chat_requests())
    capsys.readouterr()
    flight = InFlight(monkeypatch)
    assert main([*args, "--jobs", "2"]) == 0
    s = summary_of(capsys.readouterr().out)
    assert flight.most == 2
    assert (s["episodes"], s["stored"], s["unchanged"]) == (EPISODES, EPISODES - len(stored), len(stored))
    assert s["calls"] + s["cached"] == EPISODES and s["cached"] >= len(stored)   # one attempt each
    final = llm_revisions(dataset)
    assert all(len(v) == 1 for v in final.values())   # nothing labelled twice
    assert all(final[e][0].id == stored[e][0].id for e in stored)
    assert server.idle()
    asked = server.chat_requests()[before:]
    assert set(asked) == {200} and len(asked) == s["calls"] == sum(
        final[e][0].info["usage"]["calls"] for e in final if e not in stored)

    # tokens and cost in each revision's info
    for [rev] in final.values():
        u = rev.info["usage"]
        assert rev.author == f"llm:openai:{MODEL}" and rev.info["backend"] == f"openai:{MODEL}"
        assert u["prompt_tokens"] > 100 and u["completion_tokens"] > 0 and u["calls"] + u["cached_calls"] == 1
        assert rev.info["price_known"] and rev.info["cost_usd"] == round(
            (u["billed_prompt_tokens"] * 1 + u["billed_completion_tokens"] * 2) / 1e6, 6)
    # the server held every reply to the schema sent with it (json_object + schema): a list of exactly 2 integers
    replies = [json.loads(p.read_text()) for p in (dataset / CACHE_DIR).glob("*.json")]
    assert len(replies) >= EPISODES and all(len(parse_answer(r["text"])) == 2 for r in replies)

    # once more: every reply from the cache, the server not asked, nothing stored
    assert main([*args, "--jobs", "2"]) == 0
    again = summary_of(capsys.readouterr().out)
    assert (again["calls"], again["cached"], again["stored"], again["unchanged"]) == (0, EPISODES, 0, EPISODES)
    assert server.idle() and len(server.chat_requests()) == before + s["calls"]
