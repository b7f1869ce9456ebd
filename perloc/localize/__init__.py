"""Localize: verified re-ranking, camera pose from the depth model, a calibrated probability.

>>> from perloc.localize import Localizer
>>> answer = Localizer("demo_output/dataset/models/fv128").localize(image)
"""

from perloc.localize.batch import fit_confidence, localize_photos
from perloc.localize.confidence import ConfidenceMap
from perloc.localize.localizer import (
    Localization,
    LocalizeConfig,
    LocalizeError,
    Localizer,
    Support,
)

__all__ = ["ConfidenceMap", "Localization", "LocalizeConfig", "LocalizeError", "Localizer",
           "Support", "fit_confidence", "localize_photos"]
