"""The results tables of the README and docs/, written from the results files that commands
wrote, and checked against the code they depend on.

A table stands between two markers that say where it comes from:

    <!-- numbers: id=demo-recall source=demo_output/evaluation/results.md
         command="make demo" commit=2398e22 depends=perloc/features,perloc/learn -->
    | method | r@1 | ... |
    <!-- /numbers -->

``write PAGE ID SOURCE [--commit REV]`` replaces the table ``ID`` of ``PAGE`` with the one
in ``SOURCE`` (the first Markdown table of a ``.md`` file, or of its part under a heading
with ``FILE.md#TEXT``, or a ``.csv`` file as a table) and
records the commit of the code that wrote it (default: the current one).

A table whose ``depends`` paths changed in a later commit is *old*: the page itself shows,
on the line under the table, when it was measured and how many commits have touched its code
since (``age`` writes that line; ``write`` removes it). ``check [PAGE...]`` fails (exit 1)
for a table whose line is missing or wrong, and for one older than ``MAX_COMMITS`` commits
to its code or ``MAX_DAYS`` days: then it must be re-measured. There is no waiver.

    python tools/numbers.py check
    python tools/numbers.py age
    python tools/numbers.py write docs/demo.md demo-recall demo_output/evaluation/results.md
"""

from __future__ import annotations

import argparse
import csv
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"<!-- numbers:(?P<attrs>.*?)-->\n(?P<body>.*?)<!-- /numbers -->"
                   r"(?P<age>\n\*measured at [^\n]*\*)?", re.S)
# An old table must be re-measured once its code has moved this far from it.
MAX_COMMITS = 30
MAX_DAYS = 14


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
    """The first Markdown table in a ``.md`` file, or a ``.csv`` file as one; with
    ``FILE.md#TEXT``, the first table after the first heading that has TEXT."""
    path, _, heading = str(source).partition("#")
    source = Path(path)
    if source.suffix == ".csv":
        with open(source, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            raise SystemExit(f"numbers: {source}: no rows")
        lines = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
        lines += ["| " + " | ".join(r) + " |" for r in rows[1:]]
        return "\n".join(lines) + "\n"
    lines, started = [], False
    text = source.read_text().splitlines()
    if heading:
        at = next((i for i, line in enumerate(text)
                   if line.startswith("#") and heading in line), None)
        if at is None:
            raise SystemExit(f"numbers: {source}: no heading with {heading!r}")
        text = text[at + 1:]
    for line in text:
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
            attrs.pop("stale", None)
            age = Age(attrs, Path(git("rev-parse", "--show-toplevel", cwd=page.parent)))
            new = (marker(attrs) + "\n" + table_of(source) + "<!-- /numbers -->"
                   + (age.line() if age.known else ""))
            page.write_text(text[:m.start()] + new + text[m.end():])
            return
    raise SystemExit(f"numbers: {page}: no table with id={table_id}")


class Age:
    """How far a table's code has moved since the commit it was measured at."""

    def __init__(self, attrs: dict[str, str], repo: Path):
        self.commit = attrs["commit"]
        self.known = subprocess.run(["git", "cat-file", "-e", f"{self.commit}^{{commit}}"],
                                    cwd=repo, capture_output=True).returncode == 0
        if not self.known:
            return
        self.newer = git("rev-list", f"{self.commit}..HEAD", "--", *attrs["depends"].split(","),
                         cwd=repo).split()
        stamp = int(git("show", "-s", "--format=%ct", self.commit, cwd=repo))
        self.date = time.strftime("%Y-%m-%d", time.gmtime(stamp))
        self.days = (time.time() - stamp) / 86400

    def line(self) -> str:
        """The line the page shows under an old table ("" for a current one)."""
        if not self.newer:
            return ""
        n = len(self.newer)
        return (f"\n*measured at {self.commit} on {self.date}; {n} later "
                f"commit{'s' if n > 1 else ''} touch{'' if n > 1 else 'es'} its code*")


def check(pages: list[Path], repo: Path = ROOT) -> int:
    """Print each table's state; the number of tables that fail."""
    failures = 0
    for page in pages:
        for attrs, m in blocks(page):
            name = f"{page.relative_to(repo)}: {attrs.get('id', '?')}"
            missing = [k for k in ("id", "command", "commit", "depends") if k not in attrs]
            if missing:
                print(f"FAIL {name}: the marker lacks {', '.join(missing)}")
                failures += 1
                continue
            if "stale" in attrs:
                print(f"FAIL {name}: stale= waivers are gone: re-measure it (write), or let "
                      "the page show its age (age)")
                failures += 1
                continue
            age = Age(attrs, repo)
            if not age.known:  # a shallow clone: say so rather than fail on what it cannot see
                print(f"?    {name}: commit {age.commit} is not in this clone's history")
                continue
            shown = m.group("age") or ""
            if not age.newer and not shown:
                print(f"ok   {name} (commit {age.commit}, {attrs['command']})")
                continue
            if shown != age.line():
                want = age.line().strip() or "no age line"
                print(f"FAIL {name}: the page must show {want!r} under the table, not "
                      f"{shown.strip() or 'nothing'!r}: python tools/numbers.py age")
                failures += 1
            elif len(age.newer) > MAX_COMMITS or age.days > MAX_DAYS:
                print(f"FAIL {name}: measured at {age.commit} ({age.date}), {len(age.newer)} "
                      f"later commits touch {attrs['depends']} (latest {age.newer[0][:7]}): "
                      f"older than {MAX_COMMITS} commits or {MAX_DAYS} days, re-measure it")
                failures += 1
            else:
                print(f"old  {name}: {shown.strip()}")
    return failures


def mark_age(pages: list[Path], repo: Path = ROOT) -> None:
    """Write (or remove) the age line under every table of ``pages``."""
    for page in pages:
        text = page.read_text()
        out, last = [], 0
        for attrs, m in blocks(page):
            if "commit" not in attrs or "depends" not in attrs:
                continue
            age = Age(attrs, repo)
            if not age.known:
                continue
            end = m.end("body") + len("<!-- /numbers -->")
            out += [text[last:end], age.line()]
            last = m.end()
        out.append(text[last:])
        new = "".join(out)
        if new != text:
            page.write_text(new)
            print(f"numbers: {page.relative_to(repo)}: age lines written")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="verb", required=True)
    for verb in ("check", "age"):
        sub.add_parser(verb).add_argument("pages", nargs="*", type=Path)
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
    pages = [p.resolve() for p in pages]
    if args.verb == "age":
        mark_age(pages, ROOT)
        return 0
    return 1 if check(pages, ROOT) else 0


if __name__ == "__main__":
    sys.exit(main())
