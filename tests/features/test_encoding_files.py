"""Encoders are stored without pickle: arrays and JSON, loaded back identically; a pickle
where an encoder is expected is refused and never executed."""

from __future__ import annotations

import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from perloc.features.encoding_folder import Encoding, load_encoder
from perloc.features.methods import EncodeError, parse_method


def _lists(rng, n: int = 12) -> list[np.ndarray]:
    centres = rng.normal(size=(40, 128)).astype(np.float32)
    return [np.abs(centres[rng.integers(0, 40, 300)] + 0.1 * rng.normal(size=(300, 128)))
            .astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("method", ["bow50", "fv8"])
def test_stored_encoder_encodes_like_the_fitted_one(tmp_path, method):
    warnings.filterwarnings("ignore")
    rng = np.random.default_rng(0)
    lists = _lists(rng)
    encoder = parse_method(method)
    matrix = encoder.fit_encode(np.concatenate(lists), lists)
    encoder.sift_ = {"max_keypoints": 500}
    enc = Encoding(tmp_path / "enc").write(encoder, matrix, [f"{i}.jpg" for i in range(12)])
    loaded = load_encoder(enc.folder)
    assert type(loaded) is type(encoder) and loaded.sift_ == {"max_keypoints": 500}
    new = _lists(np.random.default_rng(1), 3)
    a, b = encoder.encode(new), loaded.encode(new)
    again = load_encoder(enc.folder).encode(new)
    if sp.issparse(a):
        a, b, again = a.toarray(), b.toarray(), again.toarray()
    assert a.dtype == b.dtype and np.array_equal(b, again)  # loading is deterministic
    # BOW is bit for bit; FV within float32 rounding: scikit-learn's PCA leaves its
    # components non-contiguous, stored ones are contiguous, and BLAS sums in another order
    np.testing.assert_allclose(a, b, rtol=0, atol=0 if method.startswith("bow") else 1e-6)
    stored = enc.matrix()
    assert np.array_equal(stored.toarray() if sp.issparse(stored) else stored,
                          matrix.toarray() if sp.issparse(matrix) else matrix)


class _Exploit:
    """Unpickling this creates a file: the proof that the pickle ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_pickle_in_place_of_the_encoder_is_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    folder = tmp_path / "dataset" / "encodings" / "fv128"
    folder.mkdir(parents=True)
    payload = pickle.dumps(_Exploit(marker))
    # an encoding of an early perloc: the pickled model.pkl is refused with the way out
    (folder / "model.pkl").write_bytes(payload)
    with pytest.raises(EncodeError, match="re-encode with 'perloc encode"):
        load_encoder(folder)
    # a pickle where the arrays are expected, and one as a pickled object array
    (folder / "encoder.json").write_text('{"kind": "fv", "parameters": {}}')
    (folder / "encoder.npz").write_bytes(payload)
    with pytest.raises(EncodeError, match="not a plain array file"):
        load_encoder(folder)
    obj = np.empty(1, dtype=object)
    obj[0] = _Exploit(marker)
    with open(folder / "encoder.npz", "wb") as f:
        np.savez(f, fisher_pca_mean=obj)
    with pytest.raises(EncodeError, match="not a plain array file|incomplete"):
        load_encoder(folder)
    assert not marker.exists()


def test_cli_refuses_an_old_pickled_encoding_in_one_line(tmp_path, capsys):
    from perloc.cli import main

    folder = tmp_path / "encodings" / "fv128"
    folder.mkdir(parents=True)
    (folder / "model.pkl").write_bytes(pickle.dumps({"perloc_version": "0.1.0"}))
    (folder / "manifest.json").write_text('{"kind": "fv", "method": "fv128"}')
    assert main(["encode", str(tmp_path), "--method", "fv128", "--queries", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "re-encode" in err, err
