"""A perloc process loads no more than it uses: scikit-learn and scipy.stats (about a second
of CPU to import) are loaded where a model is fitted or a test is computed, not by every
command and every Dask worker (benchmarks/bench_startup.py)."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("sklearn", "scipy.stats", "matplotlib")


def _loaded(code: str) -> list[str]:
    run = subprocess.run([sys.executable, "-c", code + "\nimport json, sys\nprint(json.dumps("
                          f"[m for m in {HEAVY!r} if m in sys.modules]))"],
                         capture_output=True, text=True, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_the_cli_and_the_steps_a_worker_runs_load_no_fitting_library():
    assert _loaded("import perloc.cli\ntry:\n    perloc.cli.main(['--help'])\n"
                   "except SystemExit:\n    pass") == []
    # what a Dask worker unpickles for the features, encoding, training and localization
    assert _loaded("import perloc.features, perloc.features.encode, perloc.learn, "
                   "perloc.localize, perloc.evaluate.evaluate") == []


def test_a_fit_loads_what_it_needs():
    code = ("import numpy as np\nfrom perloc.features.fisher import FisherEncoder\n"
            "x = np.random.default_rng(0).standard_normal((400, 8)).astype('float32')\n"
            "FisherEncoder(n_components=4, pca_dim=4).fit(x)")
    assert "sklearn" in _loaded(code)
