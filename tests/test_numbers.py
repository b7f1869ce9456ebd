"""tools/numbers.py: a table is written from its results file between markers, and the check
shows its age once the code it depends on changes after the commit it records, and fails
when that line is missing or past the bound."""

from __future__ import annotations

import subprocess

import pytest

from tools.numbers import MAX_COMMITS, check, main, mark_age


def _git(repo, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo,
                   check=True, capture_output=True)


def test_tables_are_written_from_results_and_show_their_age_until_a_bound(tmp_path, capsys):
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
    # code changes again: the page shows the table's age, and a waiver no longer passes
    (repo / "code" / "f.py").write_text("x = 3\n")
    _git(repo, "commit", "-qam", "a refactor")
    capsys.readouterr()
    waived = page.read_text().replace(" -->\n| method", " stale='a refactor' -->\n| method")
    page.write_text(waived)
    assert check([page], repo) == 1
    assert "stale= waivers are gone" in capsys.readouterr().out
    page.write_text(waived.replace(" stale='a refactor'", ""))
    assert check([page], repo) == 1  # old, and the page does not say so
    assert "the page must show" in capsys.readouterr().out
    mark_age([page], repo)
    text = page.read_text()
    assert "<!-- /numbers -->\n*measured at " in text
    assert "; 1 later commit touches its code*" in text
    assert text.endswith("after\n")
    assert check([page], repo) == 0
    assert "old  page.md: t" in capsys.readouterr().out
    mark_age([page], repo)
    assert page.read_text() == text  # idempotent
    # past the bound it fails until re-measured
    for i in range(MAX_COMMITS):
        (repo / "code" / "f.py").write_text(f"x = {4 + i}\n")
        _git(repo, "commit", "-qam", f"change {i}")
    mark_age([page], repo)
    assert f"{MAX_COMMITS + 1} later commits touch its code" in page.read_text()
    assert check([page], repo) == 1
    assert "re-measure it" in capsys.readouterr().out
    assert main(["write", str(page), "t", str(results)]) == 0
    assert "measured at" not in page.read_text()
    assert check([page], repo) == 0


def test_a_table_under_a_heading_of_the_results_file(tmp_path):
    from tools.numbers import table_of

    results = tmp_path / "benchmark.md"
    results.write_text("# run\n| a |\n|---|\n| city 1 |\n\n## Pooled over 3 cities\n"
                       "text\n| a |\n|---|\n| pooled |\n\n## next\n| a |\n|---|\n| no |\n")
    assert table_of(results) == "| a |\n|---|\n| city 1 |\n"
    assert table_of(tmp_path / "benchmark.md#Pooled") == "| a |\n|---|\n| pooled |\n"
    with pytest.raises(SystemExit, match="no heading with 'Missing'"):
        table_of(tmp_path / "benchmark.md#Missing")
