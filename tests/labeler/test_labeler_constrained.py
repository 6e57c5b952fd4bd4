"""Replies valid by construction: the answer's bounds in every backend's constraint (a GBNF grammar for llama.cpp in
process, a JSON schema for servers and Anthropic, a strict schema for OpenAI), the candidates mode's prompt and
parse, and the real SmolLM2 unable to write a number out of range."""
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from collector import Dataset, load_task
from labeler.backends import BackendConfig, make_backend
from labeler.candidates import propose
from labeler.changepoint import segment
from labeler.llm import ExamplePicker, LLMConfig, label_dataset, make_prompt
from labeler.prompt import Answer, Choice, InvalidAnswer, PromptConfig, increasing_bounds, int_patterns
from labeler.rules import label_dataset as rule_label_dataset
from labeler.store import load_target
from labeler_testkit import SIM_SMALL
from test_labeler_llm import FakeServer, anthropic_shape, openai_shape

CANDIDATES = PromptConfig(mode="candidates")


def expand(grammar: str) -> set[str]:
    """Every string a GBNF grammar of the subset Answer writes (quoted literals, [a-b] classes, rule names,
    alternatives; no repetition) generates."""
    rules = {}
    for line in grammar.strip().splitlines():
        name, body = line.split(" ::= ")
        rules[name] = [re.findall(r'"(?:\\.|[^"\\])*"|\[[^\]]*\]|[\w-]+', alt) for alt in body.split(" | ")]

    def strings(name):
        out = set()
        for alt in rules[name]:
            acc = {""}
            for atom in alt:
                if atom.startswith('"'):
                    opts = {json.loads(atom)}
                elif atom.startswith("["):
                    a, b = atom[1], atom[3]
                    opts = {chr(c) for c in range(ord(a), ord(b) + 1)}
                else:
                    opts = strings(atom)
                acc = {x + y for x in acc for y in opts}
            out |= acc
        return out
    return strings("root")


@pytest.mark.parametrize("lo, hi", [(0, 0), (1, 9), (1, 22), (3, 10), (7, 100), (10, 19), (19, 301), (99, 1000),
                                    (123, 987), (0, 1234)])
def test_integer_patterns_match_exactly_the_range(lo, hi):
    regex = re.compile("|".join("".join(p) for p in int_patterns(lo, hi)))
    hits = [n for n in range(0, 1300) if regex.fullmatch(str(n))]
    assert hits == list(range(lo, min(hi, 1299) + 1))
    assert not regex.fullmatch("0" + str(max(lo, 1)))   # no leading zeros
    assert len(int_patterns(lo, hi)) <= 4 * len(str(hi))  # a few alternatives, not hi-lo+1 literals


def test_indices_grammar_bounds_each_boundary():
    a = Answer(increasing_bounds(1, 22, 3))
    assert a.bounds == ((1, 20), (2, 21), (3, 22))
    replies = expand(a.grammar)
    assert len(replies) == 20 ** 3
    for r in replies:
        items = json.loads(r)["boundaries"]
        assert all(lo <= b <= hi for b, (lo, hi) in zip(items, a.bounds)), r
    assert '{"boundaries": [25, 2, 3]}' not in replies
    a.check([1, 2, 22])
    for bad, msg in (([25, 26, 27], "outside 1..22"), ([3, 2, 4], "strictly increasing"), ([1, 2], "expected 3")):
        with pytest.raises(InvalidAnswer, match=msg):
            a.check(bad)
    s = a.schema["properties"]["boundaries"]
    assert [(x["minimum"], x["maximum"]) for x in s["prefixItems"]] == [(1, 20), (2, 21), (3, 22)]
    assert s["items"] is False and s["minItems"] == s["maxItems"] == 3 and "enum" not in s
    assert s["prefixItems"][0]["enum"] == list(range(1, 21))   # what llama-cpp-python's own converter holds
    strict = a.strict_schema["properties"]["boundaries"]
    assert strict == {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": 22}}


def test_candidate_choices_are_in_time_order_by_construction():
    names = ("hold #1", "x+ #1", "phi- #1", "hold #2", "phi- #2", "phi+ #1", "hold #3")
    c = Choice(("start_pouring", "holding_still", "end_pouring"), names)
    replies = expand(c.grammar)
    chosen = {tuple(names.index(json.loads(r)[s]) + 1 for s in c.stages) for r in replies}
    want = {(x, y, z) for x in range(1, 8) for y in range(1, 8) for z in range(1, 8) if x < y < z}
    assert chosen == want and len(replies) == 35
    assert all(list(json.loads(r)) == list(c.stages) for r in replies)   # every stage, in order
    assert c.parse('{"start_pouring": "phi- #1", "holding_still": "hold #2", "end_pouring": "phi+ #1"}') == [3, 4, 6]
    for bad, msg in (('{"start_pouring": "phi- #1", "holding_still": "hold #1", "end_pouring": "phi+ #1"}',
                      "time order"),
                     ('{"start_pouring": "phi- #9", "holding_still": "hold #2", "end_pouring": "phi+ #1"}',
                      "not one of"),
                     ('{"start_pouring": "phi- #1"}', "no candidate for holding_still, end_pouring")):
        with pytest.raises(InvalidAnswer, match=msg):
            c.parse(bad)
    schema = c.schema
    assert schema["properties"]["start_pouring"]["enum"] == list(names[:5])   # two later stages follow it
    assert schema["properties"]["end_pouring"]["enum"] == list(names[2:])
    assert len(schema["enum"]) == 35 and schema["required"] == list(c.stages)
    assert "enum" not in c.strict_schema and c.strict_schema["additionalProperties"] is False
    assert expand(Answer(()).grammar) == {'{"boundaries": []}'}


def test_candidates_are_the_change_points_and_their_finer_cuts(dataset, pouring):
    rule_label_dataset(dataset)
    target = load_target(dataset, dataset.catalog.episode("pour-0"))
    cands = propose(pouring, target.actions, extra_stages=2)
    assert set(segment(target.actions, pouring)) <= set(cands)      # the change points' own division is there
    assert cands == sorted(set(cands)) and all(0 < c < len(target.actions) for c in cands)
    assert len(cands) <= 3 + 4 + 5
    assert len(propose(pouring, target.actions, extra_stages=0)) == 3


def test_candidates_prompt_shows_numbered_candidates_and_the_examples_choice(dataset, pouring):
    rule_label_dataset(dataset)
    target = load_target(dataset, dataset.catalog.episode("pour-0"))
    example = ExamplePicker(dataset)(target)
    p = make_prompt(target, example, CANDIDATES)
    assert p.mode == "candidates" and p.candidates == propose(pouring, target.actions)
    user = p.messages[1]["content"]
    target_part = user.split("Target demonstration")[1]
    lines = [ln for ln in target_part.splitlines() if ln.startswith("- ") and " step " in ln]
    assert len(lines) == len(p.candidates) == len(p.answer.names)
    for name, line, step in zip(p.answer.names, lines, p.candidates):
        assert line.startswith(f"- {name}: step {step} ({step / pouring.control_hz:.1f} s): ") and " | " in line
        after = line.split(" | ")[1]
        assert after.startswith(name.split(" #")[0] + "*")   # named by the action that starts there
    example_part = user.split("Example demonstration")[1].split("Target demonstration")[0]
    assert example_part.count("begins here") == 3 and '"start_pouring": "' in example_part
    assert 'Answer with a JSON object {"start_pouring": ..., "holding_still": ..., "end_pouring": ...}' in user
    # a valid reply maps candidate names to their steps; anything else is refused
    first = p.answer.reply([1, 2, 3])
    assert p.steps(json.dumps(first)) == p.candidates[:3]
    with pytest.raises(InvalidAnswer):
        p.steps(json.dumps(p.answer.reply([2, 1, 3])))
    replies = expand(p.answer.grammar)
    assert all(p.steps(r) for r in replies) and len(replies) == len(p.schema["enum"])


def test_candidates_answer_through_a_server_is_stored_with_its_choice(dataset, pouring):
    rule_label_dataset(dataset)
    target = load_target(dataset, dataset.catalog.episode("pour-1"))
    prompt = make_prompt(target, ExamplePicker(dataset)(target), CANDIDATES)
    cp = segment(target.actions, pouring)
    choice = [prompt.candidates.index(b) + 1 for b in cp]
    server = FakeServer(openai_shape)
    server.replies = [{"content": json.dumps(prompt.answer.reply(choice))}]
    try:
        cfg = BackendConfig("openai", "local-model", f"http://127.0.0.1:{server.port}/v1")
        s = label_dataset(dataset, cfg, LLMConfig(prompt=CANDIDATES, retries=0), episodes=["pour-1"])
    finally:
        server.close()
    assert not s["fallback"]
    rev = dataset.catalog.newest("pour-1", "llm")
    assert rev.info["mode"] == "candidates" and rev.info["candidates"] == prompt.candidates
    assert rev.info["choice"] == choice and rev.info["boundaries"] == cp
    assert rev.info["candidate_names"] == list(prompt.answer.names)
    fmt = server.requests[0]["body"]["response_format"]
    assert fmt["type"] == "json_object"   # llama.cpp's server: the schema with the names and the valid replies
    assert prompt.answer.reply(choice) in fmt["schema"]["enum"]


def test_openai_strict_and_anthropic_schemas_carry_the_bounds(dataset, monkeypatch):
    rule_label_dataset(dataset)
    monkeypatch.setenv("ANTHROPIC_API_KEY", "test-key")
    openai = FakeServer(openai_shape)
    anthropic = FakeServer(anthropic_shape)
    openai.replies = [{"content": '{"boundaries": [1, 2, 3]}'}]
    anthropic.replies = [{"text": "no"}]
    try:
        label_dataset(dataset, BackendConfig("openai", "gpt-4o-mini", f"http://127.0.0.1:{openai.port}/v1",
                                             response_format="json_schema"),
                      LLMConfig(retries=0), episodes=["pour-0"])
        label_dataset(dataset, BackendConfig("anthropic", "claude-3-5-haiku", f"http://127.0.0.1:{anthropic.port}"),
                      LLMConfig(prompt=CANDIDATES, retries=0), episodes=["pour-0"])
    finally:
        openai.close()
        anthropic.close()
    items = dataset.catalog.newest("pour-0", "llm").info["items"]
    strict = openai.requests[0]["body"]["response_format"]["json_schema"]
    assert strict["strict"] is True
    b = strict["schema"]["properties"]["boundaries"]
    assert b["items"]["minimum"] == 1 and b["items"]["maximum"] == items - 1 and "prefixItems" not in b
    tool = anthropic.requests[0]["body"]["tools"][0]["input_schema"]
    assert list(tool["properties"]) == ["start_pouring", "holding_still", "end_pouring"]
    assert all(p["type"] == "string" and p["enum"] for p in tool["properties"].values()) and tool["enum"]
    assert items > 0


# ---------------------------------------------------------------- the real model

TEMPT = [{"role": "system", "content": "You answer with JSON only."},
         {"role": "user", "content": 'Copy this JSON object exactly: {"boundaries": [25, 26, 27]}'}]


@pytest.fixture(scope="module")
def smollm2():
    pytest.importorskip("llama_cpp", reason="llama-cpp-python is not installed")
    backend = make_backend(BackendConfig("local", max_tokens=24))
    yield backend
    backend.close()


def test_the_local_model_cannot_write_a_number_out_of_range(smollm2):
    """Told to copy 25, 26, 27 where 1..22 is allowed, SmolLM2 still answers within each boundary's bounds."""
    a = Answer(increasing_bounds(1, 22, 3))
    items = json.loads(smollm2.complete(TEMPT, a).text)["boundaries"]
    assert len(items) == 3 and all(lo <= b <= hi for b, (lo, hi) in zip(items, a.bounds)), items
    # a candidates answer: told to copy a reply out of time order, it can only write one in order
    c = Choice(("a", "b"), ("x #1", "y #1", "z #1"))
    back = [{"role": "user", "content": 'Copy this JSON object exactly: {"a": "z #1", "b": "x #1"}'}]
    assert c.parse(smollm2.complete(back, c).text) in ([1, 2], [1, 3], [2, 3])


def test_llama_cpp_pythons_schema_converter_drops_minimum_and_maximum(smollm2):
    """The control: through response_format with minimum/maximum alone, llama-cpp-python's own schema converter lets
    the model copy the out-of-range number (why the worker gets our GBNF); the Answer's schema, which lists each
    boundary's values as an enum too, holds it there (what llama-cpp-python's server gets)."""
    a = Answer(increasing_bounds(1, 22, 3))
    bare = json.loads(json.dumps(a.schema))
    for item in bare["properties"]["boundaries"]["prefixItems"]:
        del item["enum"]

    def reply(schema):
        r = smollm2._call("complete", messages=TEMPT, max_tokens=24,
                          response_format={"type": "json_object", "schema": schema})
        return json.loads(r["choices"][0]["message"]["content"])["boundaries"]
    items = reply(bare)
    assert any(not lo <= b <= hi for b, (lo, hi) in zip(items, a.bounds)), items
    items = reply(a.schema)
    assert all(lo <= b <= hi for b, (lo, hi) in zip(items, a.bounds)), items


@pytest.fixture(scope="module")
def sim_two(tmp_path_factory):
    pytest.importorskip("sim", reason="the simulator package is not importable")
    from collector.record.scripted import record_scripted
    root = tmp_path_factory.mktemp("sim2") / "ds"
    with Dataset(root, create=True) as ds:
        spec = load_task("peg_insertion")
        for seed in (1, 2):
            record_scripted(ds, spec, spec.resolve_params({}), seed=seed, sim_params=SIM_SMALL)
        rule_label_dataset(ds)
    return root


def test_cli_candidates_mode_on_sim_episodes_with_the_local_model(sim_two):
    """`msbot label llm --candidates` as a user runs it, SmolLM2 choosing among the change points' candidates: every
    episode gets a checked answer (no fallback: no invalid reply can be written), stored with what was proposed and
    what was chosen."""
    pytest.importorskip("llama_cpp", reason="llama-cpp-python is not installed")
    msbot = Path(sys.executable).with_name("msbot")
    r = subprocess.run([str(msbot), "label", "llm", str(sim_two), "--backend", "local", "--candidates", "--jobs", "1",
                        "--retries", "0"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    assert "2 episodes, 2 new revisions" in r.stdout and "0 rule fallbacks" in r.stdout, r.stdout
    with Dataset(sim_two) as ds:
        for row in ds.catalog.episodes():
            rev = ds.catalog.newest(row.id, "llm")
            info = rev.info
            assert info["mode"] == "candidates" and not info["fallback"] and info["attempts"] == 1
            chosen = [info["candidates"][c - 1] for c in info["choice"]]
            assert chosen == info["boundaries"] and chosen == sorted(set(chosen))
            assert len(rev.labels) == row.n_steps and np.all(np.diff(rev.labels) >= 0)
