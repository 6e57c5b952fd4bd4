"""bench/paper_table.py's plan: best.pt chosen by rollouts that act as the table's evaluation does, priced in the
estimate; a plan.json written before a field existed still opens its run."""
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


def test_a_plan_json_from_before_a_field_still_opens_its_run(tmp_path, capsys):
    old = json.loads(json.dumps(asdict(pt.Plan())))
    del old["rollouts"]
    (tmp_path / "plan.json").write_text(json.dumps(old))
    assert pt.main(["--plan", "--out", str(tmp_path)]) == 0
    assert pt.main(["--plan", "--out", str(tmp_path), "--rollouts", "2"]) == 2
    assert "holds a run with another plan" in capsys.readouterr().err
    assert pt.main(["--plan", "--out", str(tmp_path / "new"), "--rollouts", "0"]) == 2
    assert capsys.readouterr().err.strip() == "paper_table: error: --rollouts must be at least 1"
