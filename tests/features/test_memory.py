"""A step that would not fit in the machine's memory says so before it starts: the one
part of an encoding that grows with the area is its database matrix (the samples the
encoders learn from are bounded)."""

from __future__ import annotations

import psutil
import pytest

from perloc.cli import main
from perloc.features.methods import parse_method
from perloc.io import NotEnoughMemory, ensure_memory


def test_the_database_matrix_is_what_grows_with_the_area():
    assert parse_method("fv128").matrix_bytes(1000) == 1000 * 128 * 4
    assert parse_method("densevlad4096").matrix_bytes(250_000) == 250_000 * 4096 * 4
    assert parse_method("bow10k").matrix_bytes(10**6) == 0  # sparse


def test_a_need_beyond_what_is_available_is_refused_in_one_line():
    ensure_memory("small", 2**20, available=2**30)
    with pytest.raises(NotEnoughMemory, match=r"big: needs about 4\.0 GiB, the machine has "
                                              r"1\.0 GiB available"):
        ensure_memory("big", 4 * 2**30, available=2**30)


def test_an_encoding_too_large_for_the_machine_stops_before_it_starts(city_dataset, capsys):
    # a Fisher vector projected to more dimensions than the machine's memory holds rows of
    dim = psutil.virtual_memory().total // 4 + 1
    before = sorted(p.name for p in (city_dataset / "encodings").glob("*"))
    assert main(["encode", str(city_dataset), "--method", "fv", "--dim", str(dim)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"encode fv{dim} of " in err[0] and "GiB available" in err[0]
    assert sorted(p.name for p in (city_dataset / "encodings").glob("*")) == before
