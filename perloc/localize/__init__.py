"""Localize: verified re-ranking, camera pose from the depth model, a calibrated probability.

>>> from perloc.localize import Localizer
>>> answer = Localizer("demo_output/dataset/models/fv128").localize(image)
"""

from perloc.localize.answer import Localization, Support
from perloc.localize.batch import fit_confidence, localize_photos
from perloc.localize.confidence import ConfidenceMap, Evidence
from perloc.localize.config import LocalizeConfig, LocalizeError
from perloc.localize.localizer import Localizer

__all__ = ["ConfidenceMap", "Evidence", "Localization", "LocalizeConfig", "LocalizeError",
           "Localizer", "Support", "fit_confidence", "localize_photos"]
