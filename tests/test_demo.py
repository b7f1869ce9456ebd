import csv

from perloc.cli import main
from perloc.collect.dataset import ViewConfig
from perloc.pipeline.demo import run_demo
from perloc.sim.city import CityConfig


def test_demo_serves_and_crawls_a_city_with_history(tmp_path, capsys):
    small = CityConfig(seed=2, blocks=(1, 1))
    views = ViewConfig(yaws=4, pitches=(4.0,), size=(96, 72), depth=True)
    dataset = run_demo(tmp_path, city_config=small, zoom=0, views=views)
    out = capsys.readouterr().out
    assert "http://127.0.0.1:" in out and "panoramas saved" in out
    with open(dataset / "panoramas.csv") as f:
        rows = list(csv.DictReader(f))
    assert len({r["date"] for r in rows}) == 3  # every capture, through temporal links
    assert len(list((dataset / "views").glob("@*.jpg"))) == 4 * len(rows)
    # a rerun reuses the finished crawl
    again = run_demo(tmp_path, city_config=small, zoom=0, views=views)
    assert again == dataset and "0 failed" in capsys.readouterr().out


def test_demo_command_line_help(capsys):
    try:
        main(["demo", "--help"])
    except SystemExit as exc:
        assert exc.code == 0
    assert "--output" in capsys.readouterr().out


def test_demo_refuses_no_query_photos(tmp_path, capsys):
    assert main(["demo", "--queries", "0", "-o", str(tmp_path / "out")]) == 2
    assert "--queries 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before anything was built
