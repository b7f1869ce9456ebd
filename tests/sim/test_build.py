"""Query photos written by build: the same bytes from a pool of processes, and resumed."""

from __future__ import annotations

from perloc.sim.build import write_queries


def test_query_photos_from_a_pool_are_byte_identical_and_resume(small_city, tmp_path):
    kwargs = {"query_pano_width": 512, "size": (160, 120), "progress": False}
    write_queries(small_city, tmp_path / "one", 5, **kwargs)
    write_queries(small_city, tmp_path / "pool", 5, workers=2, **kwargs)
    names = sorted(p.name for p in (tmp_path / "one" / "queries").iterdir())
    assert len(names) == 5
    for name in names:
        assert (tmp_path / "one" / "queries" / name).read_bytes() == \
            (tmp_path / "pool" / "queries" / name).read_bytes()
    table = (tmp_path / "one" / "queries.csv").read_text()
    assert table == (tmp_path / "pool" / "queries.csv").read_text()
    # an interrupted run: the photos there are kept, the missing one rendered again
    kept = tmp_path / "one" / "queries" / names[0]
    lost = tmp_path / "one" / "queries" / names[-1]
    before = kept.stat().st_mtime_ns
    lost.unlink()
    (tmp_path / "one" / "queries.csv").unlink()
    write_queries(small_city, tmp_path / "one", 5, **kwargs)
    assert kept.stat().st_mtime_ns == before
    assert lost.read_bytes() == (tmp_path / "pool" / "queries" / names[-1]).read_bytes()
    assert (tmp_path / "one" / "queries.csv").read_text() == table
