"""What perloc build's two sequences (an area, perloc/pipeline/build.py; a folder of images,
build_images.py) share: the step runner, the settings file they read, the check's reuse, the
build's record, its summary and its page. Neither build imports the other."""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from html import escape
from pathlib import Path

import psutil

from perloc.errors import PerlocError
from perloc.features.extract import extract_features
from perloc.io import atomic_write_json, atomic_write_text
from perloc.layout import (
    BUILD_PAGE,
    BUILD_RECORD,
    CHECK_RECORD,
    DATASET,
    DENSE_GRIDS,
    FEATURES,
)
from perloc.localize import LocalizeConfig
from perloc.parallel import release_shared_cluster

DEFAULT_SETTINGS = Path(__file__).with_name("tuning100.json")  # the benchmark's frozen ones


class BuildError(PerlocError):
    """A build that cannot go on as asked."""


def checked(out: Path, inputs: dict) -> dict | None:
    """The check's result kept in ``out`` when it was made from these inputs, else None."""
    try:
        done = json.loads((out / CHECK_RECORD).read_text())
        if done["inputs"] == json.loads(json.dumps(inputs)):
            return done["result"]
    except (OSError, ValueError, KeyError, TypeError):
        pass  # not checked yet, or with other inputs
    return None


def folder_size(path: Path) -> int:
    """Bytes of a folder's files, or of one file."""
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


class StageMonitor:
    """Wall time and peak RSS of one stage, for this process and all its children.

    A thread samples the process tree every ``interval`` seconds; ``on_tick`` is called
    with the elapsed time every ``heartbeat`` seconds so that a killed run still leaves
    how long its unfinished stage ran.
    """

    def __init__(self, interval: float = 0.5, heartbeat: float = 30.0,
                 on_tick: Callable[[float, int], None] | None = None) -> None:
        self.interval, self.heartbeat, self.on_tick = interval, heartbeat, on_tick
        self.peak_rss = 0
        self.elapsed = 0.0
        self._stop = threading.Event()

    @staticmethod
    def tree_rss() -> int:
        me = psutil.Process(os.getpid())
        total = 0
        for p in [me, *me.children(recursive=True)]:
            try:
                total += p.memory_info().rss
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass
        return total

    def _run(self) -> None:
        last_beat = time.monotonic()
        while not self._stop.wait(self.interval):
            self.peak_rss = max(self.peak_rss, self.tree_rss())
            now = time.monotonic()
            if self.on_tick and now - last_beat >= self.heartbeat:
                last_beat = now
                self.on_tick(now - self._t0, self.peak_rss)

    def __enter__(self) -> StageMonitor:
        self._t0 = time.monotonic()
        self.peak_rss = self.tree_rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_rss = max(self.peak_rss, self.tree_rss())
        self.elapsed = time.monotonic() - self._t0


# the steps of both builds that localize photos on the workers
LOCALIZING_STEPS = ("confidence", "check")


@dataclass
class StepRunner:
    """Runs a build's steps in order, saying which, and records each one's time and the
    peak RSS of the process tree while it ran (its Dask workers included)."""

    record: dict
    steps: tuple[str, ...]
    progress: bool = True

    def __call__(self, label: str, what):
        if label in LOCALIZING_STEPS:
            # on fresh workers: their localizers and grid caches would come on top of what
            # the workers of the steps before kept (the 2x2 build's check: 4.22 GiB, with
            # fresh workers 3.3); the other steps share theirs (a start costs seconds)
            release_shared_cluster()
        t0 = time.perf_counter()
        if self.progress:
            print(f"[{self.steps.index(label) + 1}/{len(self.steps)}] {label}", flush=True)
        with StageMonitor() as monitor:
            result = what()
        self.record["steps"].append({"step": label,
                                     "seconds": round(time.perf_counter() - t0, 1),
                                     "peak_rss_mb": round(monitor.peak_rss / 2 ** 20)})
        return result


def features_step(dataset: Path, root: Path, names: list[str], workers: int | None,
                  progress: bool = True) -> str:
    """The images' rootSIFT features, then the dense grids the verification matches
    (``dense.h5``, the localizer's own grid): made once here, where localizing the tuning
    and check photos would otherwise make each shortlisted view's grid again in every
    worker whose cache had dropped it."""
    features = extract_features(root, names, dataset / FEATURES, n_workers=workers,
                                progress=progress)
    grids = extract_features(root, names, dataset / DENSE_GRIDS, LocalizeConfig().dense,
                             n_workers=workers, progress=progress)
    return f"{features}\n{grids}"


def finish_record(record: dict, out: Path, config, model: Path, enc, threshold: float
                  ) -> dict:
    """The build's record completed (the model, the sizes, the threshold, the config) and
    written with its page."""
    dataset = out / DATASET
    record["model"] = str(model.relative_to(out))
    record["sizes"] = {"dataset": folder_size(dataset), "model": folder_size(model),
                       "features": folder_size(dataset / FEATURES),
                       "dense_grids": folder_size(dataset / DENSE_GRIDS),
                       "encoding": folder_size(enc.folder)}
    record["threshold"] = threshold
    record["config"] = json.loads(json.dumps(asdict(config), default=str))
    atomic_write_json(out / BUILD_RECORD, record)
    atomic_write_text(out / BUILD_PAGE, build_html(record))
    return record


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _check_line(c: dict) -> str:
    precision = "-" if c["precision"] is None else f"{100 * c['precision']:.1f}%"
    return (f"{c['what']}: {100 * c['right']:.1f}% right within {c['right_radius']:g} "
            f"{c['units']}; at the {100 * c['precision_target']:.0f}% threshold "
            f"{100 * c['answered']:.1f}% answered, {precision} of them right; "
            f"ECE {c['ece']:.3f}")


def summary_text(record: dict, out: Path) -> str:
    """The lines ``perloc build`` prints at the end."""
    c = record["check"]
    times = ", ".join(f"{s['step']} {s['seconds']:.0f} s" for s in record["steps"])
    peak = max((s.get("peak_rss_mb", 0) for s in record["steps"]), default=0)
    sizes = record["sizes"]
    lines = [
        f"built:   {out / record['model']}  ({record['encoding']}; dataset "
        f"{_mb(sizes['dataset'])}, of which dense grids {_mb(sizes.get('dense_grids', 0))}; "
        f"model {_mb(sizes['model'])})",
        f"steps:   {times}; peak RSS {peak / 1024:.2f} GiB",
        f"check:   {_check_line(c)}",
    ]
    if "queries" in c:
        lines.append(f"queries: {_check_line(c['queries'])}")
    if "scale" in record:
        s = record["scale"]
        lines.append(f"world:   {s['units']}; right within {s['right']:g} "
                     f"({s['sources']['right']}), negatives farther than "
                     f"{s['negative_radius']:g} ({s['sources']['negative_radius']})")
    return "\n".join([*lines, f"page:    {out / BUILD_PAGE}",
                      f"serve:   perloc serve {out / record['model']}"])


def _check_table(c: dict) -> str:
    precision = "-" if c["precision"] is None else f"{100 * c['precision']:.1f}%"
    return (f"<p>{c['what']}.</p><table><tr><th>right within {c['right_radius']:g} "
            f"{c['units']}</th><th>answered at the threshold</th>"
            "<th>precision of answers</th><th>ECE</th></tr>"
            f"<tr><td>{100 * c['right']:.1f}%</td><td>{100 * c['answered']:.1f}%</td>"
            f"<td>{precision}</td><td>{c['ece']:.3f}</td></tr></table>")


def build_html(record: dict) -> str:
    """The build's page, in the report's style."""
    from perloc.evaluate.report import page_html

    c = record["check"]
    rows = "".join(f"<tr><td>{escape(s['step'])}</td><td>{s['seconds']:.1f}</td>"
                   f"<td>{s.get('peak_rss_mb', '-')}</td></tr>" for s in record["steps"])
    sizes = "".join(f"<tr><td>{escape(k)}</td><td>{_mb(v)}</td></tr>"
                    for k, v in record["sizes"].items())
    body = [
        "<h1>perloc build</h1>",
        f"<p>Model <code>{escape(record['model'])}</code> ({escape(record['encoding'])}); "
        f"serve it with <code>perloc serve {escape(record['model'])}</code>.</p>",
        "<h2>Self-check</h2>", _check_table(c),
    ]
    if "queries" in c:
        body += ["<h2>Labelled queries</h2>", _check_table(c["queries"])]
    if "scale" in record:
        s = record["scale"]
        body.append(f"<h2>World</h2><p>Units: {escape(s['units'])}; right within "
                    f"{s['right']:g} ({escape(s['sources']['right'])}); hard negatives "
                    f"farther than {s['negative_radius']:g} "
                    f"({escape(s['sources']['negative_radius'])}).</p>")
    body += [
        "<h2>Steps</h2><table><tr><th>step</th><th>seconds</th><th>peak RSS (MiB)</th></tr>"
        + rows + "</table>",
        "<h2>Sizes</h2><table><tr><th>what</th><th>size</th></tr>" + sizes + "</table>",
    ]
    return page_html("perloc build", body)
