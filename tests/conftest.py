"""Shared test fixtures.

Tests that read the real data in ``../shared`` use the ``shared`` fixture: it
skips with a reason when the folder is absent (a user's fresh clone) and fails
instead when ``PERLOC_REQUIRE_SHARED=1`` (CI).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from perloc.cpu import pin

pin()  # before any test module imports numpy: the same kernels on every x86-64 CPU


try:
    from hypothesis import HealthCheck, settings
except ImportError:  # the fuzz tests need the test extra; the others do not
    settings = None

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REQUIRE_SHARED = os.environ.get("PERLOC_REQUIRE_SHARED") == "1"


# Hypothesis profiles of the fuzz tests (tests/*/test_fuzz.py): "ci" (the default) runs a
# few hundred examples per parser, the same ones on every run; "fuzz" (HYPOTHESIS_PROFILE=fuzz,
# `make fuzz`) runs HYPOTHESIS_MAX_EXAMPLES (10,000) random ones. A hang is caught by the
# per-call timeout of tests/fuzzing.py rather than a deadline, which a loaded machine would
# make flaky.
if settings is not None:
    _SLOW = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much,
             HealthCheck.large_base_example]
    settings.register_profile("ci", max_examples=200, derandomize=True, deadline=None,
                              suppress_health_check=_SLOW, print_blob=True)
    settings.register_profile(
        "fuzz", max_examples=int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "10000")),
        deadline=None, suppress_health_check=_SLOW, print_blob=True)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_report_header(config) -> str:
    """The numeric platform the pinned results are compared on (tests/pinned.py)."""
    from tests.pinned import numeric_platform

    return f"perloc numeric platform: {numeric_platform()}"


# The modules that take longest, longest first (their wall seconds in the suite at 3c253e7,
# PERLOC_TEST_CPU): pytest-xdist hands whole modules out in the order of the collection
# (`--no-loadscope-reorder` in the Makefile; by default it orders them by their number of
# tests, which put these last), so the run does not end with one process on a long module
# and the other idle. The second builds the session city while the first module, which
# does not need it, runs: no process waits for it (at 07394b7 one waited 65 s). The other
# modules follow in the order they are collected.
LONGEST_FIRST = (
    "tests/pipeline/test_benchmark.py", "tests/evaluate/test_evaluate.py",
    "tests/pipeline/test_build.py", "tests/localize/test_self_tuning.py",
    "tests/pipeline/test_scale.py", "tests/features/test_interrupt.py",
    "tests/learn/test_interrupt.py", "tests/collect/test_fuzz.py",
    "tests/collect/test_crawler.py", "tests/localize/test_dense_localize.py",
    "tests/test_readme.py", "tests/evaluate/test_interrupt.py",
)


def pytest_collection_modifyitems(session, config, items) -> None:
    rank = {module: i for i, module in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(rank)))  # stable


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With PERLOC_TEST_CPU=FILE: each test's CPU seconds appended to FILE (its process's,
    its reaped subprocesses' and Dask workers', its wall seconds), setup and teardown
    included, then its node id, its pytest-xdist process and when it ended: where the
    suite's CPU goes and how the processes share it (docs/reliability.md)."""
    path = os.environ.get("PERLOC_TEST_CPU")
    if not path:
        yield
        return
    import resource
    import time

    def cpu(who: int) -> float:
        r = resource.getrusage(who)
        return r.ru_utime + r.ru_stime

    own, children, start = cpu(resource.RUSAGE_SELF), cpu(resource.RUSAGE_CHILDREN), \
        time.monotonic()
    yield
    with open(path, "a") as f:  # one short line per write: both processes' lines stay whole
        f.write(f"{cpu(resource.RUSAGE_SELF) - own:.1f}\t"
                f"{cpu(resource.RUSAGE_CHILDREN) - children:.1f}\t"
                f"{time.monotonic() - start:.1f}\t{item.nodeid}\t"
                f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')}\t{time.time():.1f}\n")


def textured_photos(paths: list, min_keypoints: int = 100) -> list:
    """The photos (paths, in order) with at least ``min_keypoints`` SIFT keypoints: a test
    about what is done with an answer needs a photo that gets one (some query photos face a
    blank wall close up, and are answered "unknown, too few features")."""
    import cv2

    from perloc.features.sift import SiftConfig, extract

    return [p for p in paths
            if len(extract(cv2.imread(str(p)), SiftConfig())[0]) >= min_keypoints]


def shared_dir() -> Path:
    if not SHARED.is_dir():
        message = f"needs the shared test data at {SHARED}"
        if REQUIRE_SHARED:
            pytest.fail(message + " (PERLOC_REQUIRE_SHARED=1)")
        pytest.skip(message)
    return SHARED


@pytest.fixture
def shared() -> Path:
    return shared_dir()


def CASSETTES(shared: Path) -> Path:  # noqa: N802 - reads like a constant
    return shared / "fixtures/streetview/streetview"


def load_cassette(path: Path) -> list[dict]:
    """The interactions of a recorded vcrpy cassette."""
    yaml = pytest.importorskip("yaml")
    with open(path, encoding="utf-8") as f:
        return yaml.safe_load(f)["interactions"]


def unwrap_jsonp(body: str) -> object:
    return json.loads(body[body.index("(") + 1 : body.rindex(")")])


@pytest.fixture
def belgravia_search(shared: Path) -> object:
    """The recorded SingleImageSearch reply of pano z80QZ1_QgCbYwj7RrmlS0Q (with depth)."""
    path = CASSETTES(shared) / "TestPanoidsOnBelgravia.test_that_panoids_are_unique.yaml"
    return unwrap_jsonp(load_cassette(path)[0]["response"]["body"]["string"])


@pytest.fixture
def belgravia_depth_payload(belgravia_search: object) -> str:
    return belgravia_search[1][5][0][5][1][2]  # type: ignore[index]


def built_once(tmp_path_factory, name: str, build) -> Path:
    """``build(folder) -> path`` once per test run, however many pytest-xdist processes
    ask: the first builds it under a file lock, the others wait and get the same path.
    What it builds is read, never written, by the tests (they copy what they change)."""
    import fcntl
    import shutil

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, shared by its worker processes
    folder, done = base / name, base / f"{name}.done"
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            done.write_text(str(build(folder).relative_to(folder)))
    return folder / done.read_text()


@pytest.fixture(scope="session")
def city_dataset(tmp_path_factory) -> Path:
    """A crawled synthetic city (loopback server) with features, BOW and FV encodings
    and encoded query photos: the input of ``perloc train``. Built once per run."""
    return built_once(tmp_path_factory, "learn-city", _build_city_dataset)


@pytest.fixture(scope="session")
def fv128_source(city_dataset, tmp_path_factory) -> Path:
    """The FV128 model of ``city_dataset`` (the small test settings, no p-values), trained
    once per run: copy it (:func:`fv128_copy`) before writing into it."""
    from dataclasses import replace

    from perloc.learn.train import train
    from tests.learn.conftest import SMALL_TRAIN

    return built_once(tmp_path_factory, "fv128-model", lambda folder: train(
        city_dataset / "encodings" / "fv128", folder / "fv128",
        replace(SMALL_TRAIN, pvalue=False), n_workers=0, progress=False))


def fv128_copy(source: Path, name: str) -> Path:
    """A copy of the shared FV128 model of its own (``name``: the module's), beside the
    source: a model finds its dataset by a relative path, so the copy keeps its depth."""
    import shutil

    from perloc.layout import LOCK_FILE

    folder = source.parent.parent / f"{name}-{os.environ.get('PYTEST_XDIST_WORKER', 'main')}"
    shutil.rmtree(folder, ignore_errors=True)
    return Path(shutil.copytree(source, folder / "fv128",
                                ignore=shutil.ignore_patterns(LOCK_FILE)))


def _build_city_dataset(out: Path) -> Path:
    from perloc.collect.dataset import ViewConfig
    from perloc.features.encode import encode_dataset, encode_queries
    from perloc.features.extract import extract_features
    from perloc.features.images import list_images
    from perloc.features.methods import parse_method
    from perloc.features.sift import SiftConfig
    from perloc.layout import FEATURES
    from perloc.pipeline.demo import run_demo
    from perloc.sim.city import DEFAULT_CAPTURES, CityConfig

    city = CityConfig(seed=21, blocks=(2, 1), captures=DEFAULT_CAPTURES[:2])
    dataset = run_demo(out, city, zoom=1, n_queries=24,
                       views=ViewConfig(yaws=6, pitches=(8.0,), size=(320, 240)))
    root, names = list_images(dataset)
    extract_features(root, names, dataset / FEATURES, SiftConfig(max_keypoints=800),
                     n_workers=2, progress=False)
    for method in ("bow1k", "fv128"):
        enc = encode_dataset(dataset, parse_method(method), sample_images=120, per_image=200,
                             progress=False)
        encode_queries(enc, out / "city" / "queries", progress=False)
    return dataset

