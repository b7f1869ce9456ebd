"""The render pool's processes end with the process that started them."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

HOLDS_POOL = """
import os, time
from perloc.sim.city import CityConfig
from perloc.sim.pool import city_pool
if __name__ == "__main__":
    pool = city_pool(CityConfig(seed=3, blocks=(1, 1)), 2)
    for f in [pool.submit(os.getpid) for _ in range(8)]:
        f.result()
    print(os.getpid(), *pool._processes, flush=True)  # keyed by the workers' pids
    time.sleep(600)
"""


def test_render_processes_end_with_a_killed_parent(tmp_path):
    script = tmp_path / "hold.py"
    script.write_text(HOLDS_POOL)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        _, *workers = map(int, proc.stdout.readline().split())
        assert workers and all(Path(f"/proc/{p}").exists() for p in workers)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() for p in workers):
        time.sleep(0.1)
    assert not [p for p in workers if Path(f"/proc/{p}").exists()]
