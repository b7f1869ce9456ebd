"""tools/numbers.py: a table is written from its results file between markers, and the check
fails once the code it depends on changes after the commit it records."""

from __future__ import annotations

import subprocess

from tools.numbers import check, main


def _git(repo, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo,
                   check=True, capture_output=True)


def test_tables_are_written_from_results_and_go_stale_with_their_code(tmp_path, capsys):
    repo = tmp_path / "repo"
    (repo / "code").mkdir(parents=True)
    (repo / "code" / "f.py").write_text("x = 1\n")
    page = repo / "page.md"
    page.write_text("intro\n")
    _git(repo, "init", "-q")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "one")
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, text=True,
                          capture_output=True).stdout.strip()
    page.write_text(f"intro\n<!-- numbers: id=t command='make demo' commit={head} "
                    "depends=code -->\n| a |\n|---|\n| 1 |\n<!-- /numbers -->\nafter\n")
    assert check([page], repo) == 0
    (repo / "code" / "f.py").write_text("x = 2\n")
    _git(repo, "commit", "-qam", "code changed")
    assert check([page], repo) == 1
    assert "FAIL page.md: t" in capsys.readouterr().out
    # re-measured: the table comes from the results file, with the new commit
    results = tmp_path / "results.csv"
    results.write_text("method,r@1\nFV128 raw,36.7\n")
    assert main(["write", str(page), "t", str(results)]) == 0
    text = page.read_text()
    assert "| FV128 raw | 36.7 |" in text and "| 1 |" not in text and text.endswith("after\n")
    assert check([page], repo) == 0
    # or it stands for a stated reason
    (repo / "code" / "f.py").write_text("x = 3\n")
    _git(repo, "commit", "-qam", "a refactor")
    page.write_text(page.read_text().replace(" -->\n| method", " stale='a refactor' -->\n"
                                             "| method"))
    assert check([page], repo) == 0
    assert "stands because: a refactor" in capsys.readouterr().out
