"""The documentation site: the command-line page is the parser's, the site builds with no broken link or anchor, and
the README stays a front page."""
import argparse
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))

import gen_cli  # noqa: E402


def test_the_cli_page_is_what_the_parser_says():
    assert (ROOT / "docs" / "cli.md").read_text() == gen_cli.render(), \
        "docs/cli.md differs from the argument parser: run python docs/gen_cli.py and commit docs/cli.md"


def test_the_cli_page_has_every_command_and_option():
    from collector.cli import build_parser
    page = gen_cli.render()
    for path, sub, _ in gen_cli.commands(build_parser()):
        heading = f"\n## {' '.join(path)}\n"
        assert heading in page
        section = page.split(heading)[1].split("\n## ")[0]
        for action in sub._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help") and action.help != argparse.SUPPRESS:
                    assert re.search(rf"\| `(.*, )?{re.escape(option)}[ `,]", section), f"{heading.strip()}: {option}"


def test_mkdocs_builds_strict(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    for page in ("index.html", "cli/index.html", "benchmarks/index.html", "policy-log/index.html"):
        assert (tmp_path / "site" / page).is_file(), page


def test_every_benchmark_and_diagnosis_is_listed():
    page = (ROOT / "docs" / "benchmarks.md").read_text()
    for script in sorted((ROOT / "bench").glob("*.py")) + sorted((ROOT / "bench").glob("*.sh")):
        assert f"bench/{script.name}" in page, f"bench/{script.name} is not on docs/benchmarks.md"
    research = (ROOT / "research" / "README.md").read_text()
    for script in sorted((ROOT / "research").glob("*.py")):
        assert f"`{script.name}" in research, f"research/{script.name} is not in research/README.md"


def test_docs_carry_no_issue_numbers_or_diary_dates():
    """Dates belong to a measurement (the benchmarks page) or to the research log's own history."""
    for page in [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md"]:
        text = page.read_text()
        assert not re.search(r"\bissues? #?\d+", text, re.I), f"{page.name}: an issue number"
        if page.name not in ("benchmarks.md", "policy-log.md"):
            assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text), f"{page.name}: a dated line"


def test_the_readme_is_a_front_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250
    assert lines[2:6] == [   # lines 3-6: the two commands users and CI run
        "```bash",
        "bash .ci/setup && .venv/bin/msbot collect data/demo --task pouring --teleop scripted --episodes 3 && "
        ".venv/bin/msbot info data/demo",
        "bash .ci/setup --test && .venv/bin/python -m pytest",
        "```"]
