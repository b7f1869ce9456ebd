"""The FV vocabulary's EM shown iteration by iteration is the fit in one go, bit for bit."""

from __future__ import annotations

import numpy as np
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture

from perloc.features.fisher import FisherEncoder


def test_the_em_shown_iteration_by_iteration_is_the_fit_in_one_go(capsys):
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(i, 1 + i / 10, (400, 32)) for i in range(6)])
    x = x.astype(np.float32)
    shown = FisherEncoder(pca_dim=8, n_components=8, gmm_iter=100).fit(x, progress=True)
    bar = capsys.readouterr().err
    assert "FV vocabulary (EM)" in bar
    y = PCA(8, random_state=0).fit(x).transform(x)
    once = GaussianMixture(8, covariance_type="diag", max_iter=100, random_state=0,
                           reg_covar=1e-4).fit(y)
    assert 1 < once.n_iter_ < 100  # it stopped by converging, as the shown fit must
    assert f" {once.n_iter_}/100 " in bar  # the bar counted each iteration
    for name in ("weights_", "means_", "covariances_"):
        assert np.array_equal(getattr(once, name), getattr(shown.gmm_, name)), name


def test_a_fitted_encoder_pickles_and_unpickles_in_a_fresh_process(tmp_path):
    import pickle
    import subprocess
    import sys

    rng = np.random.default_rng(1)
    x = rng.random((3000, 32)).astype(np.float32)
    fitted = FisherEncoder(pca_dim=8, n_components=8, gmm_iter=10).fit(x)
    (tmp_path / "encoder.pkl").write_bytes(pickle.dumps(fitted))
    np.save(tmp_path / "x.npy", x[:50])
    np.save(tmp_path / "want.npy", fitted.transform_one(x[:50]))
    # a process that has not fitted one: the GMM's class is found by its name
    code = ("import pickle, sys, numpy as np\n"
            "from pathlib import Path\n"
            "d = Path(sys.argv[1])\n"
            "e = pickle.loads((d / 'encoder.pkl').read_bytes())\n"
            "assert type(e.gmm_).__name__ == 'CountedMixture'\n"
            "got = e.transform_one(np.load(d / 'x.npy'))\n"
            "assert np.array_equal(got, np.load(d / 'want.npy'))\n")
    run = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
