"""perloc: visual place recognition with per-location classifiers.

Two halves: ``perloc.collect`` builds geo-referenced datasets from street-level
panoramas; the recognition half (features, learn, evaluate) follows Gronat et
al., "Learning and calibrating per-location classifiers for visual place
recognition".
"""

__version__ = "0.1.0"

from perloc.watchdog import leave_interrupts_to_parent as _leave_interrupts_to_parent

# in a worker process perloc spawned (its parent's pid in PERLOC_PARENT_PID), the parent
# handles Ctrl-C; anywhere else this does nothing. The CPU pin and the allocator's settings
# are not applied here: ``perloc.cpu.pin()`` (the CLI and the tests call it first)
_leave_interrupts_to_parent()
