"""perloc: visual place recognition with per-location classifiers.

Two halves: ``perloc.collect`` builds geo-referenced datasets from street-level
panoramas; the recognition half (features, learn, evaluate) follows Gronat et
al., "Learning and calibrating per-location classifiers for visual place
recognition".
"""

__version__ = "0.1.0"

from perloc.allocator import keep_freed_memory as _keep_freed_memory
from perloc.cpu import idle_threads_sleep as _idle_threads_sleep
from perloc.cpu import pin_avx2_paths as _pin_avx2_paths
from perloc.watchdog import leave_interrupts_to_parent as _leave_interrupts_to_parent

_pin_avx2_paths()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)
_idle_threads_sleep()  # library threads with no work sleep instead of spinning (perloc/cpu.py)
_keep_freed_memory()  # freed arrays' pages kept for the next ones (perloc/allocator.py)
_leave_interrupts_to_parent()  # in a worker process perloc spawned: the parent handles Ctrl-C
