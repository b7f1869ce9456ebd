"""What a perloc process costs before it does any work: ``perloc --help``, a Dask step's
two worker processes loading perloc's features code, three steps' clusters in one
process (their workers forked from perloc's fork server against spawned ones), and a
step's tasks without Dask's statistical profiler against with it.

perloc imports scikit-learn (and the scipy.stats it loads) where a model is fitted, not when
a module loads (perloc/features/fisher.py, perloc/localize/confidence.py,
perloc/evaluate/stats.py). The peer is the same process with those imports made first, as
perloc made them before: ``python -c "import sklearn.decomposition, ...; <the same>"``.
Runs alternate; each case's CPU time (user + system, its worker processes included) and
wall time, medians of ``--repeat`` runs, with the ratio.

    python benchmarks/bench_startup.py [--repeat 7]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import statistics
import subprocess
import sys

EAGER = "sklearn.decomposition, sklearn.mixture, sklearn.linear_model, scipy.stats"

# {eager}: the peer's imports before perloc's ("" for perloc itself)
HELP = ("import sys{eager}\nimport perloc.cli\ntry:\n"
        "    perloc.cli.main(['--help'])\nexcept SystemExit:\n    pass\n")

# two Dask workers (a shared local cluster, as a pipeline step starts it), each loading the
# features code a step's tasks unpickle (the worker's imports: what a task would cost first)
DASK = ("import sys{eager}\n"
        "def load():\n"
        "    import sys{eager}\n"
        "    import perloc.features.encode\n"
        "if __name__ == '__main__':\n"
        "    from perloc.parallel import Runner\n"
        "    with Runner(n_workers=2) as runner:\n"
        "        runner.client.run(load)\n"
        "    import multiprocessing.forkserver  # (stopped: its CPU counted, as below)\n"
        "    multiprocessing.forkserver._forkserver._stop()\n")

# three steps' clusters one after another in one process (a build's fresh workers for its
# localizing steps, a test process' many steps), each worker loading the features code:
# perloc forks them from its fork server (perloc.parallel.fork_context); the peer spawns
# each, as perloc did before. The fork server is stopped at the end (a private call of
# multiprocessing's) so that its CPU and its children's are counted.
CLUSTERS = ("import multiprocessing.forkserver\n"
            "import perloc.parallel\n"
            "def load():\n"
            "    import perloc.features.encode\n"
            "if __name__ == '__main__':\n"
            "    if {spawn}:\n"
            "        perloc.parallel._fork_workers = lambda: None\n"
            "    for _ in range(3):\n"
            "        with perloc.parallel.Runner(n_workers=2) as runner:\n"
            "            runner.client.run(load)\n"
            "    multiprocessing.forkserver._forkserver._stop()\n")

# a step's work on 2 workers: each runs the same 40 tasks of dense SIFT on a 640x480 image
# (numpy and OpenCV calls from Python, as perloc's tasks are); perloc's clusters run no
# statistical profiler (perloc.parallel.CLUSTER_CONFIG), the peer runs Dask's default one
WORK = ("import multiprocessing.forkserver\n"
        "import perloc.parallel\n"
        "def task(seed):\n"
        "    import numpy as np\n"
        "    from perloc.features.dense import dense_sift\n"
        "    image = np.random.default_rng(seed).integers(0, 255, (480, 640), np.uint8)\n"
        "    return float(dense_sift(image)[1].sum())\n"
        "if __name__ == '__main__':\n"
        "    if {profiled}:\n"
        "        perloc.parallel.CLUSTER_CONFIG = {{}}\n"
        "    with perloc.parallel.Runner(n_workers=2) as runner:\n"
        "        runner.map(task, [(i % 4,) for i in range(40)])\n"
        "    multiprocessing.forkserver._forkserver._stop()\n")

MEASURE = ("import json, resource, subprocess, sys, time\n"
           "t = time.perf_counter()\n"
           "rc = subprocess.run(sys.argv[1:], capture_output=True).returncode\n"
           "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
           "print(json.dumps({'rc': rc, 'wall': time.perf_counter() - t,"
           " 'cpu': r.ru_utime + r.ru_stime}))\n")


def _run(code: str) -> dict:
    """CPU and wall seconds of ``python -c CODE`` with every process it started."""
    run = subprocess.run([sys.executable, "-c", MEASURE, sys.executable, "-c", code],
                         capture_output=True, text=True, check=True)
    result = json.loads(run.stdout.strip().splitlines()[-1])
    if result["rc"] != 0:
        sys.exit(f"bench_startup: the case failed:\n{code}")
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args(argv)
    cases = (("perloc --help", HELP.format(eager=""), HELP.format(eager=", " + EAGER),
              "eager imports"),
             ("a Dask step's 2 workers", DASK.format(eager=""), DASK.format(eager=", " + EAGER),
              "eager imports"),
             ("3 clusters of 2 workers in one process", CLUSTERS.format(spawn=False),
              CLUSTERS.format(spawn=True), "spawned workers"),
             ("40 dense SIFT tasks on 2 workers", WORK.format(profiled=False),
              WORK.format(profiled=True), "Dask's profiler"))
    for name, code, peer_code, peer_name in cases:
        runs: dict[str, list[dict]] = {"perloc": [], "peer": []}
        for _ in range(args.repeat):
            runs["perloc"].append(_run(code))
            runs["peer"].append(_run(peer_code))
        med = {k: {m: statistics.median(r[m] for r in v) for m in ("cpu", "wall")}
               for k, v in runs.items()}
        ours, peer = med["perloc"], med["peer"]
        print(f"{name}: perloc {ours['cpu']:.2f} CPU-s, {ours['wall']:.2f} s wall; "
              f"{peer_name} {peer['cpu']:.2f} CPU-s, {peer['wall']:.2f} s wall; "
              f"{peer['cpu'] / ours['cpu']:.2f}x less CPU, "
              f"{peer['wall'] / ours['wall']:.2f}x less wall (medians of {args.repeat})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
