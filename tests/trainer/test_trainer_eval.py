"""Closed-loop evaluation: a tiny run trained on simulated demonstrations drives the simulator; results, recorded
episodes and analysis files are checked, and a bad run path is one line of error."""
import argparse
import json

import numpy as np
import pytest
import torch

from collector import Dataset, UserError, load_task
from collector.format.analysis import read_analysis

torch.set_num_threads(1)
TINY_SENSORS = {"rgb_size": [80, 60], "tactile_size": [80, 60], "depth_size": [80, 60],
                "rgb_hz": 10, "tactile_hz": 10, "depth_hz": 10}


def tiny_run(ts, out, method):
    from trainer.config import make_config
    from trainer.train import train
    cfg = make_config(method, None, "small", model__dim=16, model__heads=2, model__small_width=4,
                      model__param_dim=8, train__batch_size=8, train__threads=1, train__max_batches=2,
                      train__epochs=1)
    train(ts, out, cfg, quiet=True)
    return out


def msbot_run(trainset_root):
    """The tiny MS-Bot run the evaluation tests share, trained on first use."""
    run = trainset_root / "msbot"
    if not (run / "config.json").exists():
        tiny_run(trainset_root / "ts", run, "msbot")
    return run


POUR_90_40 = {"initial_mass_g": "90", "target_mass_g": "40"}


def one_episode(run, name, **options):
    """(the actions, the results) of one 3 s evaluation episode at 90 -> 40 g with these EvalConfig options."""
    from trainer.evaluate import EvalConfig, evaluate
    r = evaluate(run, EvalConfig(episodes=1, params=POUR_90_40, max_seconds=3.0, name=name, **options), quiet=True)
    (e,) = r["episodes"]
    with Dataset(r["dataset"]) as ds, ds.open(e["episode_id"]) as ep:
        return [int(x) for x in ep.actions()], r


@pytest.fixture(scope="module")
def pouring_trainset(tmp_path_factory):
    """Two scripted pouring demonstrations in the simulator (small sensors), built into a training set with the
    simulator's truth stages as labels."""
    from collector.record.scripted import record_scripted
    from trainer.trainset import BuildOptions, Preprocess, build
    root = tmp_path_factory.mktemp("eval")
    spec = load_task("pouring")
    with Dataset(root / "demos", create=True) as ds:
        for seed, target in ((0, "40"), (1, "60")):
            record_scripted(ds, spec, spec.resolve_params({"target_mass_g": target}), seed,
                            sim_params={"sensors": TINY_SENSORS}, max_seconds=12)
    build(root / "demos", root / "ts", BuildOptions(split=None, labels=("truth",), pre=Preprocess(image_size=(70, 52), crop=(64, 48))))
    return root


def test_msbot_closed_loop_results_and_analysis(pouring_trainset):
    from trainer.evaluate import EvalConfig, evaluate
    run = tiny_run(pouring_trainset / "ts", pouring_trainset / "msbot", "msbot")
    r = evaluate(run, EvalConfig(episodes=2, params={"initial_mass_g": "90", "target_mass_g": "60"},
                                 max_seconds=4.0, test_range=True), quiet=True)
    out = run / "eval" / "test-range-initial_mass_g90-target_mass_g60"
    saved = json.loads((out / "results.json").read_text())
    assert saved["name"] == r["name"] == out.name
    assert saved["task"] == "pouring" and saved["method"] == "msbot"
    assert saved["sim_params"]["target_offset_range_m"] == [0.0, 0.06]
    assert saved["sim_params"]["sensors"]["rgb_size"] == [80, 60]        # as the demonstrations were recorded
    (setting,) = saved["settings"]
    assert setting["parameters"] == {"initial_mass_g": 90, "target_mass_g": 60}
    assert setting["episodes"] == 2 and 0.0 <= setting["success_rate"] <= 1.0
    errors = [e["scores"]["error_g"] for e in saved["episodes"]]
    assert setting["scores"]["error_g"]["mean"] == pytest.approx(np.mean(errors))
    assert setting["scores"]["error_g"]["std"] == pytest.approx(np.std(errors))
    assert [e["seed"] for e in saved["episodes"]] == [10_000, 10_001]
    spec = load_task("pouring")
    with Dataset(out / "dataset") as ds:
        rows = ds.catalog.episodes()
        assert {row.id for row in rows} == {e["episode_id"] for e in saved["episodes"]}
        for e in saved["episodes"]:
            assert e["steps"] > 0 and e["duration_s"] <= 4.0
            assert e["ended"] in ("task", "time limit") and e["latency_ms"]["mean"] > 0
            a = read_analysis(ds.root, e["episode_id"])
            assert a is not None and len(a.step) == e["steps"]
            assert a.modalities == ("rgb", "audio", "tactile") and a.stages == spec.stages
            np.testing.assert_allclose(a.attention.sum(1), 1.0, atol=1e-4)
            np.testing.assert_allclose(a.gate.sum(1), 1.0, atol=1e-4)
            with ds.open(e["episode_id"]) as ep:   # the recorded episode: the policy's actions and every sense
                assert len(ep.actions()) == e["steps"]
                assert {"rgb", "audio", "tactile", "truth"} <= set(ep.streams)
                assert ep.meta["sim_params"]["target_offset_range_m"] == [0.0, 0.06]
    with pytest.raises(Exception, match="evaluated already"):
        evaluate(run, EvalConfig(episodes=1, params={"initial_mass_g": "90", "target_mass_g": "60"},
                                 max_seconds=1.0, test_range=True), quiet=True)


def test_history_keep_shows_the_model_only_the_last_k_actions(pouring_trainset, monkeypatch):
    """The copycat check (`msbot eval --history-keep K`): each step's model input holds the policy's last K actions
    and padding before them; the results are named after it."""
    from trainer.evaluate import EvalConfig, evaluate
    from trainer.model import MSBot
    run = msbot_run(pouring_trainset)
    seen, fuse = [], MSBot.fuse
    monkeypatch.setattr(MSBot, "fuse",
                        lambda self, tok, batch: seen.append(batch["history"][0].tolist()) or fuse(self, tok, batch))
    r = evaluate(run, EvalConfig(episodes=1, params={"initial_mass_g": "90", "target_mass_g": "40"},
                                 max_seconds=2.0, history_keep=2), quiet=True)
    assert r["name"] == "history2-initial_mass_g90-target_mass_g40" and len(seen) == r["episodes"][0]["steps"] > 3
    for h in seen:
        assert all(a == -1 for a in h[:-2]) and len(h) == 200
    assert sum(a >= 0 for a in seen[-1]) == 2


def test_temperature_draws_actions_from_the_softmax_seeded_per_episode(pouring_trainset):
    """`--temperature T`: each action is drawn from softmax(logits / T) with the episode's seed: the same seed
    repeats the episode, another draws other actions, and the draws are not the argmax (a tiny model's
    probabilities are spread); T = 0 acts by argmax."""
    run = msbot_run(pouring_trainset)
    a, r = one_episode(run, "t1-a", seed=5, temperature=1.0)
    b, _ = one_episode(run, "t1-b", seed=5, temperature=1.0)
    c, _ = one_episode(run, "t1-c", seed=6, temperature=1.0)
    g, _ = one_episode(run, "argmax", seed=5, temperature=0.0)
    assert r["config"]["temperature"] == 1.0 and len(a) > 10
    assert a == b and a != c
    assert len(set(a)) > len(set(g)) or a != g


def test_stage_temperature_replaces_the_temperature_in_its_stage(pouring_trainset):
    """--stage-temperature: every stage at 0 acts exactly as the argmax does, whatever --temperature says; one
    stage at 0 keeps the draws elsewhere."""
    from trainer.evaluate import parse_per_stage
    run = msbot_run(pouring_trainset)
    stages = load_task("pouring").stages
    argmax, _ = one_episode(run, "st-argmax", seed=5, temperature=0.0)
    cold, r = one_episode(run, "st-cold", seed=5, temperature=1.0, stage_temperature={s: 0 for s in stages})
    drawn, _ = one_episode(run, "st-drawn", seed=5, temperature=1.0)
    assert cold == argmax and drawn != argmax
    assert r["config"]["stage_temperature"] == {s: 0 for s in stages}
    assert parse_per_stage("aligning=0,holding_still:0.5") == {"aligning": "0", "holding_still": "0.5"}
    assert parse_per_stage("aligning:0+holding_still:1") == {"aligning": "0", "holding_still": "1"}


def test_stage_prior_replaces_the_prior_correction_in_its_stage(pouring_trainset):
    """--stage-prior: the correction's row for a named stage takes that stage's tau, the others keep
    --prior-correction's; every stage at 0 acts exactly as no correction does."""
    from trainer.infer import Policy
    run = msbot_run(pouring_trainset)
    stages = load_task("pouring").stages
    policy = Policy.load(run)
    policy.prior_correction, policy.prior_by = 1.0, "stage"
    full = policy.logit_shift()
    policy.stage_prior = {0: 3.0, 1: 0.0}   # the tiny set's weights lie in aligning (stage 0)
    staged = policy.logit_shift()
    assert staged.shape == full.shape == (len(stages), policy.info.num_actions) and full[0].abs().sum() > 0
    assert torch.allclose(staged[0], 3 * full[0]) and not staged[1].any() and torch.equal(staged[2:], full[2:])
    policy.prior_correction, policy.prior_by, policy.stage_prior = 0.0, "all", {0: 2.0}
    one = policy.logit_shift()   # over all samples, one stage corrected: that row only
    policy.stage_prior, policy.prior_correction = {}, 2.0
    assert torch.allclose(one[0], policy.logit_shift()) and not one[1:].any()
    drawn = {"seed": 5, "temperature": 1.0, "prior_by": "stage"}
    plain, _ = one_episode(run, "sp-none", **drawn)
    off, r = one_episode(run, "sp-off", prior_correction=5.0, stage_prior={s: 0 for s in stages}, **drawn)
    corrected, _ = one_episode(run, "sp-five", prior_correction=5.0, **drawn)
    assert off == plain and corrected != plain
    assert r["config"]["stage_prior"] == {s: 0 for s in stages} and r["name"] == "sp-off"


def test_a_second_evaluator_of_the_same_name_stops_and_leaves_the_first_alone(pouring_trainset):
    """Two evaluations into one RUN/eval/NAME: the second names the directory in one error instead of renaming
    the live one's directory aside as an interrupted evaluation; once the first is done the name is free."""
    from trainer.evaluate import EvalConfig, evaluate, writing
    run = msbot_run(pouring_trainset)
    live = run / "eval" / "busy"
    cfg = EvalConfig(episodes=1, params={"initial_mass_g": "90", "target_mass_g": "40"}, max_seconds=1.0,
                     name="busy")
    with writing(live):   # the first evaluator, mid-episode
        live.mkdir()
        (live / "marker").write_text("mine")
        with pytest.raises(UserError, match=r"eval/busy: another evaluation is writing it now"):
            evaluate(run, cfg, quiet=True)
        assert (live / "marker").read_text() == "mine"
        assert not list(live.parent.glob("busy.unfinished-*"))
    r = evaluate(run, cfg, quiet=True)   # free again: the first one's leftovers are kept aside, as after a crash
    assert r["name"] == "busy" and len(list(live.parent.glob("busy.unfinished-*"))) == 1


def test_method_without_attention_or_gate_writes_no_analysis(pouring_trainset):
    from trainer.evaluate import EvalConfig, evaluate
    run = tiny_run(pouring_trainset / "ts", pouring_trainset / "concat", "concat")
    r = evaluate(run, EvalConfig(episodes=1, params={"initial_mass_g": "120", "target_mass_g": "40"},
                                 max_seconds=2.0, name="short", distractor="clutter"), quiet=True)
    (ep,) = r["episodes"]
    assert ep["analysis"] is None and r["method"] == "concat"
    assert r["sim_params"]["distractor"] == "clutter" and r["name"] == "short"
    assert read_analysis(r["dataset"], ep["episode_id"]) is None


def msbot(argv, monkeypatch):
    """`msbot ARGV` in process, with the eval command registered (as its entry point does)."""
    import collector.cli.app as cli
    from trainer.cli_eval import register
    real = cli.build_parser

    def build():
        parser = real()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        if "eval" not in sub.choices:
            register(sub)
        return parser
    monkeypatch.setattr(cli, "build_parser", build)
    return cli.main(argv)


def test_bad_run_path_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    assert msbot(["eval", str(tmp_path / "missing"), "--episodes", "1"], monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("msbot: error: ") and "missing" in err[0]


def test_bad_options_are_one_line_exit_2(pouring_trainset, monkeypatch, capsys):
    run = msbot_run(pouring_trainset)
    for argv in (["--params", "target_mass_g=50"], ["--params", "colour=red"], ["--sim", "gravity=3"],
                 ["--episodes", "0"], ["--set", "history_keep=-1"], ["--set", "temperature=-1"],
                 ["--set", "prior_correction=-1"], ["--set", "prior_by=episode"],
                 ["--set", "stage_temperature={pouring = 0}"], ["--set", 'stage_temperature={aligning = "cold"}'],
                 ["--set", "stage_temperature={aligning = -1}"], ["--set", "stage_temperature=aligning"],
                 ["--set", "stage_prior={pouring = 0}"], ["--set", "stage_prior={aligning = -2}"],
                 ["--set", "temprature=1"], ["--set", "episodes=3"],   # misspelt; one with an option of its own
                 ["--set", "max_seconds=0"], ["--set", "precision=fp16"], ["--set", "temperature"],
                 ["--decoding", "greedy"], ["--decoding", "missing.toml"]):
        assert msbot(["eval", str(run), *argv], monkeypatch) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("msbot: error: "), err


def test_checkpoint_of_another_model_shape_is_one_line_exit_2(pouring_trainset, tmp_path, monkeypatch, capsys):
    """A run whose checkpoint no longer fits the model its config.json describes (written by another version, or
    config.json edited) names the checkpoint instead of dumping torch's state-dict report."""
    import shutil
    run = msbot_run(pouring_trainset)
    moved = shutil.copytree(run, tmp_path / "other", ignore=shutil.ignore_patterns("eval"))
    cfg = json.loads((moved / "config.json").read_text())
    cfg["model"]["param_dim"] *= 2
    (moved / "config.json").write_text(json.dumps(cfg))
    assert msbot(["eval", str(moved), "--episodes", "1"], monkeypatch) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("msbot: error: ") and "best.pt" in err[0], err
    assert "does not fit" in err[0] and "Traceback" not in err[0]


def test_test_range_comes_from_the_spec(tmp_path):
    from collector import parse_task
    from trainer.evaluate import EvalConfig, simulator_config
    spec = load_task("pouring")
    cfg = simulator_config(spec, {}, EvalConfig(test_range=True), 30.0)
    assert cfg["target_offset_range_m"] == [0.0, 0.06]
    assert "target_offset_range_m" not in simulator_config(spec, {}, EvalConfig(), 30.0)
    bad = parse_task(spec.source.replace("target_offset_range_m = [", "target_offset_cm = ["), "bad.toml")
    with pytest.raises(UserError, match=r"bad.toml: field 'test_sim.target_offset_cm'"):
        simulator_config(bad, {}, EvalConfig(test_range=True), 30.0)


def test_rollouts_score_each_epoch_in_closed_loop_and_choose_best_pt(pouring_trainset):
    """--rollouts: after the warm-up epoch the epoch's policy pours in the simulator on episodes of its own; the
    scores land in metrics.jsonl, the episodes in RUN/rollouts/, and best.pt is the epoch whose pours were closest.
    The rollouts drive the very policy that is saved, acting as their decoding says (drawn with the prior correction
    by stage here, aimed by argmax):
    `msbot eval` of the last checkpoint on the same seeds with that decoding repeats them exactly, and by plain
    argmax it acts otherwise."""
    from trainer.evaluate import EvalConfig, evaluate
    from trainer.config import make_config
    from trainer.train import ROLLOUT_SEED, train
    out = pouring_trainset / "rollouts"
    cfg = make_config("msbot", None, "small", model__dim=16, model__heads=2, model__small_width=4,
                      model__param_dim=8, train__batch_size=8, train__threads=1, train__max_batches=2,
                      train__epochs=3, train__ema=0.9, train__rollouts=1, train__rollout_seconds=2.0,
                      train__select="rollout")
    decoding = {"temperature": 1.0, "stage_temperature": {"aligning": 0.0}, "prior_correction": 1.0,
                "prior_by": "stage"}
    cfg.train.rollout_decoding = decoding
    train(pouring_trainset / "ts", out, cfg, quiet=True)
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert "rollout_error_g" not in lines[0]                      # the warm-up epoch is not rolled out
    errors = {m["epoch"]: m["rollout_error_g"] for m in lines[1:]}
    assert set(errors) == {2, 3}
    for epoch, err in errors.items():
        r = json.loads((out / "rollouts" / f"epoch-{epoch}" / "results.json").read_text())
        assert len(r["episodes"]) == 4                             # one per setting (initial x target mass)
        assert {k: r["config"][k] for k in decoding} == decoding
        assert {e["seed"] for e in r["episodes"]} == {ROLLOUT_SEED}
        assert err == pytest.approx(np.mean([e["scores"]["error_g"] for e in r["episodes"]]))
        with Dataset(out / "rollouts" / f"epoch-{epoch}" / "dataset") as ds:
            assert len(ds.catalog.episodes()) == 4
    best = torch.load(out / "best.pt", weights_only=False)
    assert best["epoch"] == min(errors, key=lambda e: (errors[e], -e))   # ties: the later epoch (score >= best)
    def actions(where):
        with Dataset(where / "dataset") as ds:
            out = []
            for row in sorted(ds.catalog.episodes(), key=lambda r: sorted(r.parameters.items())):
                with ds.open(row.id) as ep:
                    out.append(ep.actions().tolist())
            return out
    for name, how in (("last", decoding), ("argmax", {})):
        evaluate(out, EvalConfig(episodes=1, seed=ROLLOUT_SEED, max_seconds=2.0, checkpoint="last", name=name,
                                 **how), quiet=True)
    rolled = actions(out / "rollouts" / "epoch-3")
    assert actions(out / "eval" / "last") == rolled
    assert actions(out / "eval" / "argmax") != rolled


def test_select_rollout_needs_rollouts(pouring_trainset, tmp_path, monkeypatch, capsys):
    from trainer.train import selection_score
    ts = str(pouring_trainset / "ts")
    rollouts = ["--set", "train.rollouts=1"]
    for argv, word in ((["--set", "train.select=rollout"], "rollout"), (["--set", "train.rollouts=-1"], "rollout"),
                       (["--set", "train.select=rollouts", "--set", "train.rollouts=2"], "rollout"),
                       (["--set", "train.stage_samples=0"], "stage"),
                       # how the rollouts act: checked against the task before training, and only with rollouts
                       (rollouts + ["--set", "train.rollout_decoding.stage_temperature={tilting = 0}"],
                        "no such stage"),
                       (rollouts + ["--set", "train.rollout_decoding.temperature=-1"], "negative"),
                       (rollouts + ["--set", "train.rollout_decoding.temperature=warm"], "takes a number"),
                       (rollouts + ["--set", "train.rollout_decoding.prior_by=episode"], "all or stage"),
                       (rollouts + ["--set", "train.rollout_decoding.temprature=1"], "not a decoding field"),
                       (["--set", "train.rollout_decoding.temperature=1"], "needs train.rollouts")):
        # checked before anything is written: each try may use the same directory
        assert msbot(["train", ts, str(tmp_path / "r"), "--set", "train.max_batches=1", "--epochs", "1", *argv],
                     monkeypatch) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("msbot: error: ") and word in err[0], err
    assert not (tmp_path / "r").exists()
    from trainer.evaluate import EvalConfig, check_decoding
    with pytest.raises(UserError, match=r"^stage_prior 0.5: expected a mapping"):   # as a config file may say
        check_decoding(EvalConfig(stage_prior=0.5), load_task("pouring"))
    # the simulator's error where it has one (lower is better), else its success rate; no rollouts never wins
    assert selection_score({"rollout_error_g": 3.0, "rollout_success": 0.0}, "rollout") > \
        selection_score({"rollout_error_g": 4.0, "rollout_success": 1.0}, "rollout")
    assert selection_score({"rollout_success": 0.7, "rollout_inserted": 0.7}, "rollout") == 0.7
    assert selection_score({"val_acc": 0.9, "train_acc": 0.9}, "rollout") == -float("inf")


def test_action_priors_record_what_training_weighed(pouring_trainset):
    """config.json keeps the demonstrated action frequencies and those the loss weights made of them: equal
    without weights; with an onset weight the stage-ending actions weigh more."""
    from trainer.config import make_config
    from trainer.priors import action_priors
    from trainer.trainset import TrainSet
    ts = TrainSet(pouring_trainset / "ts")
    idx = ts.indices("train")
    plain = action_priors(ts, idx, make_config("msbot", None, "small", train__balance=0.0, loss__onset_weight=1.0))
    assert np.allclose(plain["raw"], plain["trained"])
    weighted = action_priors(ts, idx, make_config("msbot", None, "small", train__balance=0.0,
                                                  loss__onset_weight=10.0))
    shift = np.subtract(weighted["trained"], weighted["raw"])
    onset = (np.asarray(ts.a["since_start"][idx]) == 0) & (np.asarray(ts.a["stage_prev"][idx]) >= 0)
    ends = set(np.asarray(ts.a["action"][idx])[onset].tolist())
    others = set(range(ts.info.num_actions)) - ends
    assert min(shift[a] for a in ends) > max(shift[a] for a in others)
    # per stage the decision is taken in (the previous step's): there the action that ends the stage weighs most
    by = weighted["by_stage"]
    assert np.shape(by["raw"]) == np.shape(by["trained"]) == (ts.info.num_stages, ts.info.num_actions)
    prev = np.asarray(ts.a["stage_prev"][idx])
    for s in range(ts.info.num_stages):
        enter = set(np.asarray(ts.a["action"][idx])[onset & (prev == s)].tolist())
        if enter:
            shift = np.subtract(by["trained"][s], by["raw"][s])
            assert min(shift[a] for a in enter) > max(shift[a] for a in set(range(len(shift))) - enter)
    run = msbot_run(pouring_trainset)
    assert set(json.loads((run / "config.json").read_text())["action_prior"]) == {"raw", "trained", "by_stage"}


def copied_run(pouring_trainset, tmp_path):
    """A copy of the shared tiny MS-Bot run (without its evaluations) and its config.json, to edit."""
    import shutil
    src = pouring_trainset / "msbot"
    if not (src / "config.json").exists():
        tiny_run(pouring_trainset / "ts", src, "msbot")
    run = tmp_path / "run"
    shutil.copytree(src, run, ignore=shutil.ignore_patterns("eval"))
    return run, json.loads((run / "config.json").read_text())


def test_prior_correction_moves_the_logits_by_the_recorded_frequencies(pouring_trainset, tmp_path):
    """--prior-correction TAU acts on logits - TAU * (trained - raw): a run whose record says training weighed
    every action but one far more acts only by that one; a run without the record is one line of error."""
    from trainer.evaluate import EvalConfig, evaluate
    run, d = copied_run(pouring_trainset, tmp_path)
    keep = 1   # x+: rare in the demonstrations, so never the argmax of the run as trained
    A = len(d["action_prior"]["raw"])
    d["action_prior"]["trained"] = [r + (0.0 if a == keep else 50.0) for a, r in enumerate(d["action_prior"]["raw"])]
    (run / "config.json").write_text(json.dumps(d))
    one = {"initial_mass_g": "90", "target_mass_g": "40"}

    def actions(name, tau):
        r = evaluate(run, EvalConfig(episodes=1, params=one, max_seconds=2.0, name=name, prior_correction=tau),
                     quiet=True)
        (e,) = r["episodes"]
        with Dataset(r["dataset"]) as ds, ds.open(e["episode_id"]) as ep:
            return [int(x) for x in ep.actions()], r
    plain, _ = actions("plain", 0.0)
    corrected, r = actions("corrected", 1.0)
    assert A > 2 and len(corrected) > 5 and set(corrected) == {keep} and set(plain) != {keep}
    assert r["name"] == "corrected" and r["config"]["prior_correction"] == 1.0
    del d["action_prior"]
    (run / "config.json").write_text(json.dumps(d))
    with pytest.raises(UserError, match="action_prior"):
        actions("unrecorded", 1.0)


def test_prior_by_stage_follows_the_stage_the_rules_give_the_policys_own_actions(pouring_trainset, tmp_path):
    """--prior-by stage takes each step's shift from the row of the stage the spec's rules make of the actions
    taken so far: a record that leaves one action unweighted per stage (aligning phi-, start_pouring hold,
    holding_still phi+, end_pouring x+) walks the pour through the paper's rules, one step a stage. A run trained
    before the per-stage record gets it from its training set; without that set, one line of error."""
    from trainer.evaluate import EvalConfig, evaluate
    from trainer.infer import Policy
    run, d = copied_run(pouring_trainset, tmp_path)
    spec = Policy.load(run).spec
    keep = [spec.action(n).id for n in ("phi-", "hold", "phi+", "x+")]
    raw = d["action_prior"]["by_stage"]["raw"]
    d["action_prior"]["by_stage"]["trained"] = [[r + (0.0 if a == keep[s] else 50.0) for a, r in enumerate(row)]
                                                for s, row in enumerate(raw)]
    (run / "config.json").write_text(json.dumps(d))
    r = evaluate(run, EvalConfig(episodes=1, params={"initial_mass_g": "90", "target_mass_g": "40"},
                                 max_seconds=2.0, name="staged", prior_correction=1.0, prior_by="stage"), quiet=True)
    (e,) = r["episodes"]
    with Dataset(r["dataset"]) as ds, ds.open(e["episode_id"]) as ep:
        acts = [int(x) for x in ep.actions()]
    assert acts[:3] == keep[:3] and set(acts[3:]) == {keep[3]} and len(acts) > 5
    assert EvalConfig(prior_correction=1.0, prior_by="stage").default_name() == "prior1-by-stage"
    # the last epoch's weights are evaluated into a directory of their own, beside best.pt's
    assert EvalConfig(checkpoint="last", test_range=True).default_name() == "last-test-range"
    assert EvalConfig(checkpoint="last").default_name() == "last" != EvalConfig().default_name()
    assert r["config"]["prior_by"] == "stage"
    del d["action_prior"]["by_stage"]
    (run / "config.json").write_text(json.dumps(d))
    assert np.shape(Policy.load(run).action_prior["by_stage"]["raw"]) == np.shape(raw)   # from the training set
    d["trainset"] = str(tmp_path / "gone")
    (run / "config.json").write_text(json.dumps(d))
    with pytest.raises(UserError, match="by_stage"):
        evaluate(run, EvalConfig(episodes=1, max_seconds=2.0, name="gone", prior_correction=1.0, prior_by="stage"),
                 quiet=True)
