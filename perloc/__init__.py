"""perloc: visual place recognition with per-location classifiers.

Two halves: ``perloc.collect`` builds geo-referenced datasets from street-level
panoramas; the recognition half (features, learn, evaluate) follows Gronat et
al., "Learning and calibrating per-location classifiers for visual place
recognition".
"""

__version__ = "0.1.0"

from perloc.watchdog import leave_interrupts_to_parent as _leave_interrupts_to_parent

_leave_interrupts_to_parent()  # in a worker process perloc spawned: the parent handles Ctrl-C
