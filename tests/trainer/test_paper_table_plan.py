"""bench/paper_table.py's plan: best.pt chosen by rollouts that act as the table's evaluation does, priced in the
estimate; a plan.json written before a field existed is read as the table was then made."""
import json
import sys
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import paper_table as pt  # noqa: E402


def test_the_tables_rollouts_act_as_its_evaluation():
    plan = pt.Plan(rollouts={"pouring": 2, "peg_insertion": 0},
                   select={"pouring": "rollout", "peg_insertion": "acc"})
    for method in pt.METHODS:
        cfg = pt.run_config(plan, pt.Job("pouring", method, None, 1), 1)
        assert (cfg.train.rollouts, cfg.train.select) == (2, "rollout")
        assert cfg.train.rollout_decoding == plan.decoding("pouring", method)
    # the ablations act as MS-Bot does; the peg, without rollouts, has no rollout decoding
    ablation = pt.run_config(plan, pt.Job("pouring", "msbot", "no_stage", 0), 1)
    assert ablation.train.rollout_decoding == plan.decoding("pouring", "msbot") != {}
    peg = pt.run_config(plan, pt.Job("peg_insertion", "msbot", None, 0), 1)
    assert (peg.train.rollouts, peg.train.rollout_decoding) == (0, {})
    assert pt.run_config(pt.Plan(), pt.Job("pouring", "msbot", None, 0), 1).train.rollouts == 0
    assert pt.estimate(plan)["first"] > pt.estimate(pt.Plan())["first"]   # the rollouts cost time


def test_each_task_is_evaluated_with_its_plans_checkpoint():
    plan = pt.Plan()
    for task, dist, want in (("pouring", "in", "last"), ("pouring", "color", "last"), ("peg_insertion", "in", "best")):
        cfg = pt.eval_config(plan, pt.Job(task, "msbot", None, 2), dist)
        assert (cfg.checkpoint, cfg.seed, cfg.name) == (want, pt.eval_seed(2), dist)
        assert cfg.distractor == (None if dist == "in" else dist)


def test_a_plan_json_from_before_a_field_opens_its_run_as_it_was_made(tmp_path, capsys):
    """A field missing from plan.json means what the table did before the field existed: no rollouts opens the run
    with today's plan; no checkpoint means best.pt, so today's plan (pouring evaluates the last epoch) may not add
    to that run's table."""
    today = json.loads(json.dumps(asdict(pt.Plan())))
    assert pt.Plan().checkpoint["pouring"] == "last"
    for missing, opens in (("rollouts", True), ("checkpoint", False)):
        out = tmp_path / missing
        out.mkdir()
        (out / "plan.json").write_text(json.dumps({k: v for k, v in today.items() if k != missing}))
        assert pt.main(["--plan", "--out", str(out)]) == (0 if opens else 2)
        assert ("holds a run with another plan" in capsys.readouterr().err) != opens
    old = pt.Plan.from_dict({k: v for k, v in today.items() if k not in ("rollouts", "checkpoint")})
    assert old.checkpoint == {t: "best" for t in pt.TASKS} and old.rollouts == {t: 0 for t in pt.TASKS}
    assert pt.main(["--plan", "--out", str(tmp_path / "new"), "--rollouts", "0"]) == 2
    assert capsys.readouterr().err.strip() == "paper_table: error: --rollouts must be at least 1"
