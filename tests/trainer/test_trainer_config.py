"""The training and evaluation configuration a researcher reads: `msbot train --config/--set/--print-config` and
`msbot eval --decoding/--set`, checked against the config dataclasses; the help kept short; a run's config.json
repeating the run exactly."""
import json
import tomllib

import pytest
import torch

from collector.cli import main as msbot

TINY = ["--set", "model.dim=16", "--set", "model.heads=2", "--set", "model.small_width=4", "--set",
        "model.param_dim=8", "--set", "train.batch_size=8", "--set", "train.max_batches=2", "--epochs", "1",
        "--threads", "1"]


def options_in_help(capsys, command: str) -> list[str]:
    """The options `msbot COMMAND --help` lists (each flag once, -h/--help counted as one)."""
    with pytest.raises(SystemExit):
        msbot([command, "--help"])
    text = capsys.readouterr().out
    listed = text[text.index("options:"):].splitlines()[1:]
    return [line.split()[0].rstrip(",") for line in listed if line.startswith("  -")]


def test_help_lists_at_most_15_options_and_says_where_the_rest_went(capsys):
    train = options_in_help(capsys, "train")
    assert len(train) <= 15 and {"-h", "--config", "--set", "--print-config", "--method", "--ablate", "--epochs",
                                 "--seed", "--device", "--resume", "--precision", "--threads"} <= set(train), train
    evaluate = options_in_help(capsys, "eval")
    assert len(evaluate) <= 15 and {"--decoding", "--set", "--episodes", "--seed", "--checkpoint", "--name",
                                    "--distractor", "--test-range", "--params", "--sim"} <= set(evaluate), evaluate
    with pytest.raises(SystemExit):
        msbot(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--print-config shows every field" in text and "--set train.rollouts=2" in text


def printed(capsys, *argv) -> str:
    assert msbot(["train", "--print-config", *argv]) == 0
    return capsys.readouterr().out


def test_unknown_field_or_wrong_type_is_one_line_exit_2(capsys):
    for argv, says in ((["--set", "train.epoch=3"], "no config field 'train.epoch' (did you mean train.epochs?)"),
                       (["--set", "optim.lr=1"], "no config field 'optim.lr' (sections: model, train, loss, augment)"),
                       (["--set", "train.epochs=three"], 'train.epochs takes an integer, not "three"'),
                       (["--set", "train.epochs=2.5"], "train.epochs takes an integer, not 2.5"),
                       (["--set", "model.residual=yes"], 'model.residual takes true or false, not "yes"'),
                       (["--set", "augment.fixed=tactile"], 'augment.fixed takes a list, e.g. ["tactile"]'),
                       (["--set", "train.lr"], "expected SECTION.FIELD=VALUE"),
                       (["--set", "train.lr=-1"], "train.lr -1.0: must be positive"),
                       (["--set", "train.epochs.x=1"], "train.epochs is not a table"),
                       (["--config", "nonesuch"], "--config nonesuch: no such preset (presets: paper, ")):
        assert msbot(["train", "--print-config", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("msbot: error: ") and says in err[0], (argv, err)


def test_a_config_file_is_checked_as_set_is(tmp_path, capsys):
    bad = {"typo.toml": "[train]\nepocs = 3\n", "section.toml": "[optim]\nlr = 1\n",
           "type.toml": '[model]\ndim = "wide"\n', "method.toml": "[method.lstm.model]\ndim = 8\n",
           "broken.toml": "[train\n"}
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
        assert msbot(["train", "--print-config", "--config", str(tmp_path / name)]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"msbot: error: {tmp_path / name}: "), err


def test_print_config_round_trips_every_field(tmp_path, capsys):
    """--print-config writes every field (a None one as a comment); read back with --config it gives the same
    configuration, for the presets, the method tables of the paper table's files and a --set of every kind."""
    from dataclasses import fields

    from trainer.config import RunConfig, make_config
    for argv in ([], ["--config", "paper"], ["--config", "paper-table-pouring", "--method", "concat"],
                 ["--config", "paper-table-pouring", "--ablate", "no_state", "--seed", "4"],
                 ["--set", "train.stage_samples=512", "--set", 'augment.fixed=["tactile"]', "--set",
                  "train.rollouts=2", "--set", 'train.rollout_decoding={stage_temperature = {aligning = 0}}',
                  "--set", "train.select=rollout", "--set", "model.ablate=no_blur", "--set", "train.lr=.002"]):
        text = printed(capsys, *argv)
        doc = tomllib.loads(text)
        assert set(doc) == {"model", "train", "loss", "augment"}
        for section in (RunConfig().model, RunConfig().train, RunConfig().loss, RunConfig().augment):
            for f in fields(section):   # every field: a value, or a comment for one unset
                assert f"\n{f.name} = " in text or f"\n# {f.name} = none" in text, f.name
        (tmp_path / "printed.toml").write_text(text)
        again = printed(capsys, "--config", str(tmp_path / "printed.toml"))
        assert again.split("\n", 1)[1] == text.split("\n", 1)[1]   # all but the command line it names
        every = json.loads(json.dumps(make_config(None, None, tmp_path / "printed.toml").to_dict()))
        assert doc == {s: {k: v for k, v in part.items() if v is not None} for s, part in every.items()}
    assert "# stage_samples = none" in printed(capsys) and 'method = "concat"' in printed(
        capsys, "--config", "paper-table-pouring", "--method", "concat")
    # the file's method tables apply to the method asked for: MS-Bot hides its history, Concat and no_state do not
    hidden = {m: tomllib.loads(printed(capsys, "--config", "paper-table-pouring", *m.split()))["model"]
              ["history_dropout"] for m in ("--method msbot", "--method concat", "--ablate no_state")}
    assert hidden == {"--method msbot": 0.5, "--method concat": 0.0, "--ablate no_state": 0.0}


def test_a_toml_file_and_the_runs_config_json_train_the_same_run(pouring_ts, tmp_path, capsys):
    """`msbot train --config FILE.toml` and then `--config RUN/config.json` (the first run's own record) give the same
    effective configuration and, trained again, the same weights: a run repeats from its directory."""
    (tmp_path / "mine.toml").write_text('[model]\nencoder = "small"\ndownsample = 2\nkeypoints = true\n'
                                        "[train]\nlr = 5e-4\nbalance = 0.5\nema = 0.9\n[loss]\nonset_weight = 3.0\n")
    assert msbot(["train", str(pouring_ts / "ts"), str(tmp_path / "a"), "--config", str(tmp_path / "mine.toml"),
                  *TINY, "--seed", "3"]) == 0
    assert msbot(["train", str(pouring_ts / "ts"), str(tmp_path / "b"), "--config",
                  str(tmp_path / "a" / "config.json")]) == 0
    assert msbot(["train", str(pouring_ts / "ts"), str(tmp_path / "c"), "--config", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    runs = [json.loads((tmp_path / r / "config.json").read_text()) for r in "abc"]
    for r in runs[1:]:
        assert {k: r[k] for k in ("model", "train", "loss", "augment")} == \
            {k: runs[0][k] for k in ("model", "train", "loss", "augment")}
    assert runs[0]["train"]["seed"] == 3 and runs[0]["loss"]["onset_weight"] == 3.0
    assert runs[0]["augment"]["fixed"] == ["tactile"]   # the spec's fixed camera, resolved and recorded
    weights = [torch.load(tmp_path / r / "checkpoint.pt", weights_only=False)["model"] for r in "ab"]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    # and the printed configuration of the TOML file, as trained, is the run's
    text = printed(capsys, "--config", str(tmp_path / "a" / "config.json"))
    assert tomllib.loads(text)["augment"]["jitter"]["tactile"] == [0.0, 0.0, 0.0]


def test_eval_decoding_presets_are_recorded_in_the_results(pouring_ts, tmp_path, capsys):
    """`--decoding table` is the paper table's decoding for the run's task and method (pouring MS-Bot: drawn, the
    prior correction per stage, aiming by argmax on the logits as trained), `argmax` the paper's; a --set changes
    one field over it; results.json says which decoding made the figures."""
    run = tmp_path / "run"
    assert msbot(["train", str(pouring_ts / "ts"), str(run), *TINY]) == 0
    one = ["--episodes", "1", "--params", "initial_mass_g=90", "target_mass_g=40", "--set", "max_seconds=1"]
    for name, argv, want in (
            ("argmax", [], {"source": "argmax", "temperature": 0.0, "prior_correction": 0.0, "prior_by": "all",
                            "stage_temperature": {}, "stage_prior": {}}),
            ("table", ["--decoding", "table"],
             {"source": "table", "temperature": 1.0, "prior_correction": 1.0, "prior_by": "stage",
              "stage_temperature": {"aligning": 0.0}, "stage_prior": {"aligning": 0.0}}),
            ("cooler", ["--decoding", "table", "--set", "temperature=0.5"],
             {"source": "table --set temperature=0.5", "temperature": 0.5, "prior_correction": 1.0,
              "prior_by": "stage", "stage_temperature": {"aligning": 0.0}, "stage_prior": {"aligning": 0.0}})):
        assert msbot(["eval", str(run), *one, "--name", name, *argv]) == 0, name
        assert f"decoding: {want['source']}" in capsys.readouterr().out
        r = json.loads((run / "eval" / name / "results.json").read_text())
        assert r["decoding"] == want and r["config"]["max_seconds"] == 1.0
    # a file of its own: fields for every run, a task's table over them; one that names only other tasks is refused
    (tmp_path / "warm.toml").write_text("temperature = 2.0\n[pouring.msbot]\nprior_correction = 0.5\n")
    (tmp_path / "peg.toml").write_text("[peg_insertion]\ntemperature = 1.0\n")
    (tmp_path / "typo.toml").write_text("[pouring.msbot]\ntemprature = 1.0\n")
    assert msbot(["eval", str(run), *one, "--name", "warm", "--decoding", str(tmp_path / "warm.toml")]) == 0
    r = json.loads((run / "eval" / "warm" / "results.json").read_text())
    assert (r["decoding"]["temperature"], r["decoding"]["prior_correction"]) == (2.0, 0.5)
    assert r["decoding"]["source"] == str(tmp_path / "warm.toml")
    capsys.readouterr()
    for bad, says in (("peg.toml", "says nothing for task pouring"), ("typo.toml", "no config field 'temprature'")):
        assert msbot(["eval", str(run), *one, "--decoding", str(tmp_path / bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
