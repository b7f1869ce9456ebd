from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from perloc.cli import main


@pytest.mark.shared
def test_features_encode_queries_and_import(view_folder, tmp_path, capsys):
    data = tmp_path / "data"
    data.mkdir()
    for p in sorted(view_folder.glob("view_*.jpg")):
        (data / p.name).write_bytes(p.read_bytes())
    assert main(["features", str(data), "--workers", "1", "--max-keypoints", "800"]) == 0
    assert "12 images extracted" in capsys.readouterr().out
    assert main(["encode", str(data), "--method", "bow", "--words", "200"]) == 0
    x = sp.load_npz(data / "encodings/bow200/database.npz")
    assert x.shape == (12, 200)
    assert np.allclose(np.sqrt(x.multiply(x).sum(1)), 1, atol=1e-5)
    assert main(["encode", str(data), "--method", "fv8"]) == 0
    fv = np.load(data / "encodings/fv8/database.npy", mmap_mode="r")
    assert fv.shape == (12, 8) and np.allclose(np.linalg.norm(fv, axis=1), 1, atol=1e-5)
    queries = tmp_path / "queries"
    queries.mkdir()
    (queries / "q.jpg").write_bytes((data / "view_03.jpg").read_bytes())
    assert main(["encode", str(data), "--method", "fv8", "--queries", str(queries)]) == 0
    q = np.load(data / "encodings/fv8/queries/database.npy")
    assert int(np.argmax(fv @ q[0])) == 3  # the same image is its own best match
    # bring your own descriptors
    names = (data / "encodings/fv8/names.txt").read_text().split()
    rng = np.random.default_rng(0)
    np.save(tmp_path / "netvlad.npy", rng.normal(size=(12, 32)).astype(np.float32))
    (tmp_path / "names.txt").write_text("\n".join(reversed(names)))
    assert main(["encode", str(data), "--import", str(tmp_path / "netvlad.npy"),
                 "--names", str(tmp_path / "names.txt"), "--name", "netvlad"]) == 0
    imported = np.load(data / "encodings/netvlad/database.npy")
    raw = np.load(tmp_path / "netvlad.npy")
    assert np.allclose(imported[0], raw[-1] / np.linalg.norm(raw[-1]), atol=1e-6)
    (tmp_path / "short.txt").write_text("\n".join(names[:5]))
    capsys.readouterr()
    assert main(["encode", str(data), "--import", str(tmp_path / "netvlad.npy"),
                 "--names", str(tmp_path / "short.txt")]) == 2
    assert "12 rows but 5 names" in capsys.readouterr().err


def test_encode_errors(tmp_path, capsys):
    (tmp_path / "a.jpg").write_bytes(b"x")
    assert main(["encode", str(tmp_path), "--method", "bow"]) == 2
    assert "perloc features" in capsys.readouterr().err
    assert main(["encode", str(tmp_path), "--method", "vlad"]) == 2
    assert main(["features", str(tmp_path / "nothing")]) == 2
    assert "not a folder" in capsys.readouterr().err
