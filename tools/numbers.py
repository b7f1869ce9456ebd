"""The results tables of the README and docs/, written from the results files that commands
wrote, and checked against the code they depend on.

A table stands between two markers that say where it comes from:

    <!-- numbers: id=demo-recall source=demo_output/evaluation/results.md
         command="make demo" commit=2398e22 depends=perloc/features,perloc/learn -->
    | method | r@1 | ... |
    <!-- /numbers -->

``write PAGE ID SOURCE [--commit REV]`` replaces the table ``ID`` of ``PAGE`` with the one
in ``SOURCE`` (the first Markdown table of a ``.md`` file, or a ``.csv`` file as a table) and
records the commit of the code that wrote it (default: the current one). ``check
[PAGE...]`` fails (exit 1) for every table whose ``depends`` paths changed in a commit
after the one it records, unless the marker says why it still stands
(``stale="measured before the refactor of ...: not re-measured"``), which is printed.

    python tools/numbers.py check
    python tools/numbers.py write docs/demo.md demo-recall demo_output/evaluation/results.md
"""

from __future__ import annotations

import argparse
import csv
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"<!-- numbers:(?P<attrs>.*?)-->\n(?P<body>.*?)<!-- /numbers -->", re.S)


def attributes(text: str) -> dict[str, str]:
    return dict(part.split("=", 1) for part in shlex.split(text.replace("\n", " ")))


def marker(attrs: dict[str, str]) -> str:
    parts = [f"{k}={shlex.quote(v)}" for k, v in attrs.items()]
    return "<!-- numbers: " + " ".join(parts) + " -->"


def git(*args: str, cwd: Path = ROOT) -> str:
    run = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if run.returncode != 0:
        raise SystemExit(f"numbers: git {' '.join(args)}: {run.stderr.strip()}")
    return run.stdout.strip()


def blocks(page: Path) -> list[tuple[dict[str, str], re.Match]]:
    return [(attributes(m.group("attrs")), m) for m in BLOCK.finditer(page.read_text())]


def table_of(source: Path) -> str:
    """The first Markdown table in a ``.md`` file, or a ``.csv`` file as one."""
    if source.suffix == ".csv":
        with open(source, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            raise SystemExit(f"numbers: {source}: no rows")
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
        lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
        return "\n".join(lines) + "\n"
    lines, started = [], False
    for line in source.read_text().splitlines():
        if line.startswith("|"):
            lines.append(line)
            started = True
        elif started:
            break
    if not lines:
        raise SystemExit(f"numbers: {source}: no Markdown table in it")
    return "\n".join(lines) + "\n"


def write(page: Path, table_id: str, source: Path, commit: str | None = None) -> None:
    text = page.read_text()
    for attrs, m in blocks(page):
        if attrs.get("id") == table_id:
            attrs["source"] = str(source)
            attrs["commit"] = commit or git("rev-parse", "--short", "HEAD", cwd=page.parent)
            attrs.pop("stale", None)  # measured now
            new = marker(attrs) + "\n" + table_of(source) + "<!-- /numbers -->"
            page.write_text(text[:m.start()] + new + text[m.end():])
            return
    raise SystemExit(f"numbers: {page}: no table with id={table_id}")


def check(pages: list[Path], repo: Path = ROOT) -> int:
    """Print each table's state; the number of tables older than their code."""
    failures = 0
    for page in pages:
        for attrs, _ in blocks(page):
            name = f"{page.relative_to(repo)}: {attrs.get('id', '?')}"
            missing = [k for k in ("id", "command", "commit", "depends") if k not in attrs]
            if missing:
                print(f"FAIL {name}: the marker lacks {', '.join(missing)}")
                failures += 1
                continue
            paths = attrs["depends"].split(",")
            known = subprocess.run(["git", "cat-file", "-e", f"{attrs['commit']}^{{commit}}"],
                                   cwd=repo, capture_output=True).returncode == 0
            if not known:  # a shallow clone: say so rather than fail on what it cannot see
                print(f"?    {name}: commit {attrs['commit']} is not in this clone's history")
                continue
            newer = git("rev-list", f"{attrs['commit']}..HEAD", "--", *paths, cwd=repo).split()
            if not newer:
                print(f"ok   {name} (commit {attrs['commit']}, {attrs['command']})")
            elif "stale" in attrs:
                print(f"old  {name}: {len(newer)} later commits touch {attrs['depends']}; "
                      f"stands because: {attrs['stale']}")
            else:
                print(f"FAIL {name}: measured at {attrs['commit']}, but {len(newer)} later "
                      f"commits touch {attrs['depends']} (latest {newer[0][:7]}): re-measure "
                      "(write) or say why it stands (stale=\"...\")")
                failures += 1
    return failures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="verb", required=True)
    c = sub.add_parser("check")
    c.add_argument("pages", nargs="*", type=Path)
    w = sub.add_parser("write")
    w.add_argument("page", type=Path)
    w.add_argument("id")
    w.add_argument("source", type=Path)
    w.add_argument("--commit", help="the commit of the code that wrote SOURCE (default HEAD)")
    args = ap.parse_args(argv)
    if args.verb == "write":
        write(args.page, args.id, args.source, args.commit)
        return 0
    pages = args.pages or [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    return 1 if check([p.resolve() for p in pages], ROOT) else 0


if __name__ == "__main__":
    sys.exit(main())
