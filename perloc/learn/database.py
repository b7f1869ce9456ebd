"""The training data of the per-location classifiers: an encoding and the images' positions.

The database matrix and image names come from an encoding
(:class:`perloc.features.encoding_folder.Encoding`); the positions from
:func:`perloc.geo.positions.image_positions` (a CSV of positions, the
dataset's ``views.csv`` or ``@UTM@`` file names), in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from perloc.features.encoding_folder import Encoding, read_rows
from perloc.geo.positions import image_latlng, image_positions


@dataclass
class Database:
    """The database images of one encoding: matrix (N x d), names, metric positions (N x 2).

    ``encoding`` is where the matrix was read from; ``source`` the encoding folder in its
    dataset (for the encoded queries, the images and their local features), which is the
    same folder at training time and None when a moved model cannot reach it any more.
    """

    encoding: Encoding
    matrix: np.ndarray | sp.csr_matrix
    names: list[str]
    positions: np.ndarray  # (N, 2) metres
    kind: str  # "bow", "fv" or "import"
    checksum: str
    source: Encoding | None = None
    positions_csv: Path | None = None  # where the positions came from (None: the dataset)

    @property
    def name(self) -> str:
        """The encoding's name (``bow10k``, ``fv128``, an import's name)."""
        return self.encoding.manifest.get("method") or self.encoding.name

    @property
    def dataset(self) -> Path | None:
        """The dataset folder of the source encoding (images, features, views.csv)."""
        return self.source.dataset if self.source is not None else None

    @property
    def sparse(self) -> bool:
        return sp.issparse(self.matrix)

    def __len__(self) -> int:
        return len(self.names)

    def latlng(self, indices: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) lat/lng of the images (all, or ``indices``), NaN where unknown."""
        names = self.names if indices is None else [self.names[i] for i in indices]
        root = self.dataset if self.dataset is not None else self.encoding.folder
        return image_latlng(root, names, self.positions_csv)


def load_database(encoding: str | Path | Encoding, positions_csv: str | Path | None = None
                  ) -> Database:
    """An encoding's matrix and names with the positions of its images."""
    enc = encoding if isinstance(encoding, Encoding) else Encoding(Path(encoding))
    kind = enc.manifest.get("kind", "import")
    matrix, names = read_rows(enc.folder)
    positions = image_positions(enc.dataset, names,
                                Path(positions_csv) if positions_csv else None)
    return Database(enc, matrix, names, positions, kind, enc.checksum(), source=enc,
                    positions_csv=Path(positions_csv) if positions_csv else None)
