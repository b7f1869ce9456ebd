"""perloc: visual place recognition with per-location classifiers.

Two halves: ``perloc.collect`` builds geo-referenced datasets from street-level
panoramas; the recognition half (features, learn, evaluate) follows Gronat et
al., "Learning and calibrating per-location classifiers for visual place
recognition".
"""

__version__ = "0.1.0"
