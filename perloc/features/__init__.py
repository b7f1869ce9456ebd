"""Image representations: rootSIFT, visual vocabularies, tf-idf BOW, Fisher vectors.

The public steps: :func:`extract_features` (rootSIFT into ``features.h5``, on
Dask), :func:`encode_dataset` and :func:`encode_queries` (an encoder from the
registry :data:`ENCODERS`, e.g. ``parse_method("fv128")``), and
:class:`Encoding`, the owner of an encoding folder.
"""

from perloc.features.encode import (
    encode_dataset,
    encode_queries,
    import_descriptors,
    import_query_descriptors,
)
from perloc.features.encoding_folder import Encoding, QuerySet, load_encoder
from perloc.features.extract import extract_features
from perloc.features.images import list_images
from perloc.features.methods import ENCODERS, EncodeError, ImageEncoder, parse_method
from perloc.features.sift import SiftConfig

__all__ = ["ENCODERS", "EncodeError", "Encoding", "ImageEncoder", "QuerySet", "SiftConfig",
           "encode_dataset", "encode_queries", "extract_features", "import_descriptors",
           "import_query_descriptors", "list_images", "load_encoder", "parse_method"]
