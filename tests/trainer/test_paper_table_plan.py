"""bench/paper_table.py's plan: its runs train with the configuration files and act with the decoding file it
names, exactly as the plan did when those values were its own fields (tests/data/paper-table holds what it passed
then); each run's printed commands repeat it; best.pt chosen by rollouts that act as the table's evaluation does,
priced in the estimate; a plan.json written before a field existed is read as the table was then made."""
import json
import shlex
import sys
import tomllib
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import paper_table as pt  # noqa: E402

BEFORE = json.loads((Path(__file__).resolve().parents[1] / "data" / "paper-table" /
                     "plan-before-config-files.json").read_text())


def job_of(key: str) -> "pt.Job":
    task, row = key.split("/")[:2]
    return pt.Job(task, row, None, 0) if row in pt.METHODS else pt.Job(task, "msbot", row, 0)


def test_the_configuration_files_train_and_act_as_the_plan_did():
    """Every row of the table: the RunConfig and EvalConfig of seed 0, field for field, as the plan passed them
    before its values moved into trainer/configs/paper-table-TASK.toml and decoding/table.toml."""
    plan = pt.Plan()
    assert {f"{j.task}/{j.row}" for j in pt.first_jobs(plan)} == set(BEFORE["train"])
    for key, then in BEFORE["train"].items():
        assert json.loads(json.dumps(pt.run_config(plan, job_of(key), 1).to_dict())) == then, key
    for key, then in BEFORE["eval"].items():
        now = asdict(pt.eval_config(plan, job_of(key), key.split("/")[2]))
        assert now.pop("decoding") == "table" and now == then, key


def test_each_runs_printed_commands_repeat_it(tmp_path, capsys):
    """The commands of a run, read by msbot's own parser: the training's --print-config is the run's RunConfig,
    each evaluation's EvalConfig is the one the table evaluates with (rollouts and --quick included)."""
    import collector.cli.app as cli
    from trainer.cli_eval import eval_config
    from trainer.config import make_config
    parser = cli.build_parser()
    for plan in (pt.Plan(), pt.Plan.quick(), pt.Plan(sets=("train.rollouts=2", "train.select=rollout"))):
        for job in pt.first_jobs(plan):
            train, *evals = pt.commands(tmp_path, plan, job, threads=1)
            argv = shlex.split(train)
            assert argv[:2] == ["msbot", "train"]
            assert cli.main(argv[1:] + ["--print-config"]) == 0
            (tmp_path / "printed.toml").write_text(capsys.readouterr().out)
            want = pt.run_config(plan, job, 1).to_dict()
            assert make_config(None, None, tmp_path / "printed.toml").to_dict() == want, train
            run = pt.run_dir(tmp_path, job)   # what eval reads before it loads a model: the task and the method
            run.mkdir(parents=True, exist_ok=True)
            (run / "config.json").write_text(json.dumps({"task": job.task, "model": {"method": job.method}}))
            assert [shlex.split(e)[-1] for e in evals] == pt.distributions(job.task, job) + pt.distractor_runs(
                plan, job.task, job)
            for e in evals:
                args = parser.parse_args(shlex.split(e)[1:])
                got = asdict(eval_config(args))
                want = asdict(pt.eval_config(plan, job, args.name))
                assert got == want, e


def test_the_tables_rollouts_act_as_its_evaluation():
    plan = pt.Plan(sets=("train.rollouts=2", "train.select=rollout"))
    for method in pt.METHODS:
        cfg = pt.run_config(plan, pt.Job("pouring", method, None, 1), 1)
        assert (cfg.train.rollouts, cfg.train.select) == (2, "rollout")
        assert cfg.train.rollout_decoding == plan.decoding_of("pouring", method)
    # the ablations act as MS-Bot does, the peg as the peg is evaluated; without rollouts, no rollout decoding
    ablation = pt.run_config(plan, pt.Job("pouring", "msbot", "no_stage", 0), 1)
    assert ablation.train.rollout_decoding == plan.decoding_of("pouring", "msbot") != {}
    peg = pt.run_config(plan, pt.Job("peg_insertion", "msbot", None, 0), 1)
    assert peg.train.rollout_decoding == {"temperature": 1.0, "prior_correction": 0.0, "prior_by": "all",
                                          "stage_temperature": {}, "stage_prior": {}}
    plain = pt.run_config(pt.Plan(), pt.Job("pouring", "msbot", None, 0), 1).train
    assert (plain.rollouts, plain.rollout_decoding) == (0, {})
    assert pt.estimate(plan)["first"] > pt.estimate(pt.Plan())["first"]   # the rollouts cost time


def test_each_task_is_evaluated_with_its_plans_checkpoint():
    plan = pt.Plan()
    for task, dist, want in (("pouring", "in", "last"), ("pouring", "color", "last"), ("peg_insertion", "in", "best")):
        cfg = pt.eval_config(plan, pt.Job(task, "msbot", None, 2), dist)
        assert (cfg.checkpoint, cfg.seed, cfg.name) == (want, pt.eval_seed(2), dist)
        assert cfg.distractor == (None if dist == "in" else dist)


def test_a_plan_json_from_before_a_field_opens_its_run_as_it_was_made(tmp_path, capsys, monkeypatch):
    """A field missing from plan.json means what the table did before the field existed: no rollouts opens the run
    with today's plan; no checkpoint means best.pt, so today's plan (pouring evaluates the last epoch) may not add
    to that run's table. A plan.json from before the configurations were files says the same plan in its fields
    (the default and the quick one); one of today's whose files have changed since is another plan."""
    monkeypatch.setattr(pt, "calibration_s", lambda: pt.COST["calibration_s"])   # the estimate's timing: not read here
    def opens(doc: dict, *argv) -> bool:
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        out.mkdir()
        (out / "plan.json").write_text(json.dumps(doc))
        code = pt.main(["--plan", "--out", str(out), *argv])
        assert ("holds a run with another plan" in capsys.readouterr().err) == (code == 2)
        return code == 0
    then = BEFORE["plan"]
    assert opens(then) and opens(BEFORE["quick_plan"], "--quick") and not opens(then, "--quick")
    assert opens({k: v for k, v in then.items() if k != "rollouts"})
    assert not opens({k: v for k, v in then.items() if k != "checkpoint"})
    assert not opens({**then, "lr": 1e-3}) and not opens(then, "--epochs", "7") and opens({**then, "epochs": {
        t: 7 for t in pt.TASKS}}, "--epochs", "7")
    now = pt.plan_json(pt.Plan())
    assert opens(now) and not opens({k: v for k, v in now.items() if k != "checkpoint"})
    changed = json.loads(json.dumps(now))
    changed["resolved"]["pouring/msbot"]["loss"]["onset_weight"] = 3.0   # the file said 3 then
    added = json.loads(json.dumps(now))
    del added["resolved"]["peg_insertion/du"]["model"]["state_window"]   # a field added since, at its default
    assert not opens(changed) and opens(added)
    assert pt.main(["--plan", "--out", str(tmp_path / "new"), "--rollouts", "0"]) == 2
    assert capsys.readouterr().err.strip() == "paper_table: error: --rollouts must be at least 1"
    old = pt.Plan.from_dict({k: v for k, v in now.items() if k != "checkpoint"})
    assert old.checkpoint == {t: "best" for t in pt.TASKS}


def test_the_configuration_files_say_what_each_choice_measured():
    """The table's files are commented: the choices carry the figures they were made by (moved from the plan)."""
    root = Path(pt.__file__).resolve().parents[1] / "trainer" / "configs"
    for name in ("paper-table-pouring.toml", "paper-table-peg_insertion.toml", "decoding/table.toml"):
        text = (root / name).read_text()
        tomllib.loads(text)
        assert text.count("#") > 15 and "docs/policy-log.md" in text
