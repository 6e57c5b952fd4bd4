"""bench/label_real.py's chain on real data: the MS-Bot code's own pouring take (human teleoperation of an xArm) is
imported, labelled by change points and scored with `msbot label eval` against the code's rule stages."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import label_real  # noqa: E402

from collector import Dataset  # noqa: E402
from collector.format.stages import boundaries_from_labels  # noqa: E402


def test_a_real_take_is_imported_labelled_and_scored(tmp_path, capsys):
    out = tmp_path / "results.json"
    assert label_real.main(["--only", "msbot-code pour", "--out", str(tmp_path), "--json", str(out)]) == 0
    table = capsys.readouterr().out
    [r] = json.loads(out.read_text())
    assert (r["task"], r["episodes"], r["steps"], r["reference"]) == ("pouring", 1, 356, "rule (code)")
    with Dataset(tmp_path / "msbot-code-pour") as ds:
        [row] = ds.catalog.episodes()
        # the take's runs: hold*3, x-*92, phi-*62, hold*137, phi+*62; the code's rules cut where each run starts
        assert boundaries_from_labels(ds.catalog.newest(row.id, "rule").labels, 4) == [95, 157, 294]
        authors = {rev.author for rev in ds.catalog.revisions(row.id, "changepoint")}
    assert authors == {"changepoint:dp-categorical", "changepoint:dp-moves"}
    # a clean keyboard take: both change-point labellings find the rules' boundaries exactly
    for name in ("changepoint", "changepoint --moves"):
        s = r["scores"][name]
        assert (s["accuracy"], s["f1"], s["edit"]) == (100.0, {"10": 100.0, "25": 100.0, "50": 100.0}, 100.0), name
    assert "msbot-code pour" in table and "rule (code)" in table and "100.00" in table
