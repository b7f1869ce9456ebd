"""The library guide (docs/library.md) runs as written, on a crawled city laid out like make
demo's; the README's links lead to pages that exist."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

from perloc.pipeline.demo import DEMO_TUNING_STREAM
from perloc.sim.build import load_city, write_queries

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
LIBRARY = ROOT / "docs" / "library.md"


def library_examples() -> list[str]:
    return re.findall(r"```python\n(.*?)```", LIBRARY.read_text(), flags=re.S)


def test_readme_is_a_front_page_whose_links_exist():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    for page in [README, *sorted((ROOT / "docs").glob("*.md"))]:
        for link in re.findall(r"\]\(([^)#]+)\)", page.read_text()):
            if not link.startswith("http"):
                assert (page.parent / link).exists(), f"{page.name}: broken link {link}"
    # every page under docs/ is reachable from the front page
    linked = {Path(p).name for p in re.findall(r"\]\(docs/([^)]+)\)", text)}
    assert {p.name for p in (ROOT / "docs").glob("*.md")} - {"fuzzing.md"} <= linked


def test_readme_library_section_runs_as_written(city_dataset, tmp_path, monkeypatch, capsys):
    examples = library_examples()
    assert len(examples) >= 2
    # a copy laid out as make demo's output (its encodings, not its models): the examples
    # encode and train, which must not touch the session's shared dataset
    demo = tmp_path / "demo_output"
    shutil.copytree(city_dataset, demo / "dataset",
                    ignore=shutil.ignore_patterns("models", "evaluation", ".perloc.lock"))
    fv128 = demo / "dataset" / "encodings" / "fv128"
    before = sorted((f.name, f.stat().st_mtime_ns) for f in fv128.rglob("*"))
    shutil.copytree(city_dataset.parent / "city", demo / "city",
                    ignore=shutil.ignore_patterns("cache"))
    # make demo's tuning photos (for the localization example), fewer
    city, _ = load_city(demo / "city")
    write_queries(city, demo / "city", 24, folder="tuning", stream=DEMO_TUNING_STREAM,
                  query_pano_width=2048, progress=False)
    monkeypatch.chdir(tmp_path)
    for code in examples:
        exec(compile(code, str(LIBRARY), "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out
    recalls = re.findall(r"^(none|wnorm|pvalue) \{1: ([\d.]+), 5: ([\d.]+), 20: ([\d.]+)\}",
                         printed, flags=re.M)
    assert [r[0] for r in recalls] == ["none", "wnorm", "pvalue"], printed
    # the per-location classifiers find places on this city (chance is a few percent)
    assert all(float(r[3]) > 30 for r in recalls), printed
    # the localization example answers one photo
    assert re.search(r"^(known|unknown) ", printed, flags=re.M), printed
    # the examples leave the demo's own encodings as they were
    assert sorted((f.name, f.stat().st_mtime_ns) for f in fv128.rglob("*")) == before
