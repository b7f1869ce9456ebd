"""Per-location classifiers (thesis chapter 4): the steps in memory, and ``train``.

From an encoding to a model that answers queries: :func:`load_database`,
:func:`mine_negatives`, :func:`mine_positives` (+ :func:`positives_from_graph`),
:func:`build_problems`, :func:`fit_classifiers`, a calibration from
:data:`CALIBRATIONS` (``PValueCalibration().fit(...)``), then
:meth:`Model.from_parts`; :func:`train` does all of it into a model folder and
:func:`load_model` reads one back.
"""

from perloc.learn.calibration import CALIBRATIONS, Calibration, PValueCalibration, rank
from perloc.learn.database import Database, load_database
from perloc.learn.model import Model, ModelError, load_model
from perloc.learn.negatives import NegativeConfig, mine_negatives
from perloc.learn.positives import PositiveConfig, positives_from_graph
from perloc.learn.query import query_images
from perloc.learn.svm import Classifiers, ExemplarSVM, Problems
from perloc.learn.train import (
    TrainConfig,
    TrainError,
    build_problems,
    fit_calibrations,
    fit_classifiers,
    mine_positives,
    train,
)

__all__ = ["CALIBRATIONS", "Calibration", "Classifiers", "Database", "ExemplarSVM", "Model",
           "ModelError", "NegativeConfig", "PValueCalibration", "PositiveConfig", "Problems",
           "TrainConfig", "TrainError", "build_problems", "fit_calibrations", "fit_classifiers",
           "load_database", "load_model", "mine_negatives", "mine_positives",
           "positives_from_graph", "query_images", "rank", "train"]
