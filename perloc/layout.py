"""The literal names of every file and folder perloc writes, in one place.

    DATASET/                      written by ``perloc collect`` (:mod:`perloc.collect.dataset`)
      dataset.json  panoramas.csv  views.csv  panoramas.geojson  crawl_state.sqlite
      views/                      the perspective views (and their depth)
      synthesis.json              ``perloc synthesize``'s state in the dataset it writes
                                  (:mod:`perloc.collect.synthesize`)
      features.h5                 ``perloc features`` (:mod:`perloc.features.store`)
      encodings/<name>/           ``perloc encode`` (:mod:`perloc.features.encoding_folder`)
        manifest.json  names.txt  database.npy | database.npz  encoder.json  encoder.npz
        pixels.parts/             a dense encoding's raw vectors while it runs (then deleted)
        queries/                  the same matrix, names and manifest for query photos
      models/<name>/              ``perloc train`` (:mod:`perloc.learn.model`)
        manifest.json  timings.json  biases.npy  norms.npy  classifiers.npy | coefficients.npz
        pvalue.npz  negatives.npy  positives.npz  positions.npy  latlng.npy
        confidence.json           ``perloc fit-confidence`` (:mod:`perloc.localize.confidence`)
        self_tuning/              its tuning photos cut from the dataset's panoramas when no
          recipe.json  tuning.csv  photos/   CSV is given (:mod:`perloc.localize.self_tuning`)
        encoding/                 the encoding's essentials, so that a moved model loads
    OUT/                          ``perloc evaluate``: results.md  results.csv  ranks/  cache/
    BUILD/                        ``perloc build`` (:mod:`perloc.pipeline.build`)
      dataset/                    the DATASET above, with its encodings and models
      check/                      the self-check's photos and check.json (its result)
      build.json  build.html      each step's time, the sizes, the check
      dataset/positions.csv       a build from images (``--images``): links to them and
                                  their positions (:mod:`perloc.pipeline.build_images`)
"""

from __future__ import annotations

# in every folder a step writes: its one writer's lock (perloc.locks)
LOCK_FILE = ".perloc.lock"

# a dataset
DATASET_MANIFEST = "dataset.json"
PANORAMAS_TABLE = "panoramas.csv"
VIEWS_TABLE = "views.csv"
PANORAMAS_GEOJSON = "panoramas.geojson"
# perloc benchmark: the settings it chose on its tuning city, frozen (perloc.evaluate.tune)
SETTINGS_FILE = "settings.json"
# the streets of a world, as GeoJSON lines: the synthetic city writes it beside its queries
# (perloc sim build), the report and perloc serve draw it
STREETS_FILE = "streets.geojson"
VIEWS_FOLDER = "views"
SYNTHESIS_MANIFEST = "synthesis.json"  # a synthesized dataset: config, counts, what was left out
FEATURES = "features.h5"
# the views' dense grids of the verification (perloc.features.dense), made once with the
# features so that localizing does not make them again for every photo
DENSE_GRIDS = "dense.h5"
ENCODINGS = "encodings"
MODELS = "models"

# an encoding (and its queries/ subfolder)
MANIFEST = "manifest.json"  # in every encoding, queries and model folder
NAMES = "names.txt"
DENSE_MATRIX = "database.npy"
SPARSE_MATRIX = "database.npz"
ENCODER_PARAMETERS = "encoder.json"
ENCODER_ARRAYS = "encoder.npz"
LEGACY_ENCODER = "model.pkl"  # early perloc pickled its encoders: refused, never unpickled
QUERIES = "queries"
PIXEL_PARTS = "pixels.parts"  # a dense encoding's pass until it is done

# a model
BIASES = "biases.npy"
NORMS = "norms.npy"
CLASSIFIERS = "classifiers.npy"
COEFFICIENTS = "coefficients.npz"
PVALUE_TABLES = "pvalue.npz"
NEGATIVES = "negatives.npy"
POSITIVES = "positives.npz"
MODEL_ENCODING = "encoding"  # the encoding's essentials inside a model folder
POSITIONS = "positions.npy"  # metric positions of the database images
LATLNG = "latlng.npy"  # their lat/lng where known (NaN elsewhere)
TRAIN_TIMINGS = "timings.json"  # each training stage's wall time (not in the manifest)
SELF_TUNING = "self_tuning"  # fit-confidence's own tuning photos
CONFIDENCE_FILE = "confidence.json"  # a model's confidence map; the benchmark's, fitted on
#                                      its tuning city, in its output folder

# an evaluation
RESULTS_TABLE = "results.md"
RESULTS_CSV = "results.csv"
RESULTS_INTERVALS = "results_intervals.md"  # recall@K with 95% intervals, McNemar vs raw
RANKS = "ranks"
CACHE = "cache"

# a build (perloc build)
DATASET = "dataset"  # also the demo's and the benchmark's cities' dataset folder
CHECK_FOLDER = "check"
CHECK_RECORD = "check.json"
POSITIONS_TABLE = "positions.csv"  # a build from images: their positions (file, x, y, lat, lng)
BUILD_RECORD = "build.json"
BUILD_PAGE = "build.html"

# an export for VPR-methods-evaluation (perloc export --format vme)
VME_DATABASE = "database"  # also VME's database_images_paths.txt beside it
VME_QUERIES = "queries"  # ... and queries_images_paths.txt
VME_DATABASE_NAMES = "perloc_database_names.txt"  # perloc's names in VME's order
VME_QUERIES_NAMES = "perloc_queries_names.txt"
VME_MANIFEST = "perloc_export.json"

# an export for hloc (perloc export --format hloc)
HLOC_FEATURES = "features.h5"
HLOC_PAIRS = "pairs.txt"
HLOC_IMAGES = "images"
