"""CPU time of a perloc run with glibc's allocator as it comes, and as perloc sets it.

perloc/allocator.py keeps freed arrays' memory for the next ones (three glibc
thresholds). The peer is glibc's own adaptive threshold: the same command in the same
run, with ``MALLOC_PERTURB_=0`` in its environment (a variable that changes nothing by
itself, but makes perloc leave the allocator alone). Runs alternate, each in its own
output folder; the command's CPU time (user + system, its processes included), its page
faults and its peak memory are printed with the ratio, and the results tables of the
two settings are compared line by line, timing columns aside (they must be the same).

    python benchmarks/bench_allocator.py [--repeat 1] [--command "benchmark --tiny"]
"""

from __future__ import annotations

from perloc.cpu import pin

pin()  # before numpy loads: the same kernels on every x86-64 CPU (perloc/cpu.py)

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETTINGS = {"glibc's adaptive threshold": {"MALLOC_PERTURB_": "0"}, "perloc's": {}}


def _run(command: list[str], out: Path, extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    code = ("import resource, subprocess, sys, json, time\n"
            "t = time.perf_counter()\n"
            "rc = subprocess.run(sys.argv[1:]).returncode\n"
            "r = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
            "print(json.dumps({'rc': rc, 'wall': time.perf_counter() - t, 'user': r.ru_utime,"
            " 'sys': r.ru_stime, 'faults': r.ru_minflt, 'peak_mb': r.ru_maxrss / 1024}))\n")
    run = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "perloc.cli",
                          *command, "-o", str(out)], env={**env, **extra},
                         capture_output=True, text=True)
    result = json.loads(run.stdout.strip().splitlines()[-1])
    if result["rc"] != 0:
        sys.exit(f"bench_allocator: {' '.join(command)} failed: {run.stderr[-2000:]}")
    return result


def _cpu(m: dict) -> float:
    return m["user"] + m["sys"]


def _tables(out: Path) -> list[str]:
    """Every results table's lines under ``out``, its paths and timing columns left out
    (a timing is not a result)."""
    lines = []
    for page in sorted(out.rglob("*.md")):
        timed: set[int] = set()
        for line in page.read_text().replace(str(out), "OUT").splitlines():
            if not line.startswith("|"):
                timed = set()
                continue
            cells = line.split("|")
            if not timed and not line.startswith("|---"):
                timed = {i for i, c in enumerate(cells) if any(
                    t in c for t in ("ms/", "/s", "seconds", "time"))} or {-1}
            lines.append("|".join(c for i, c in enumerate(cells) if i not in timed))
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--command", default="benchmark --tiny")
    args = parser.parse_args()
    command = shlex.split(args.command)
    runs: dict[str, list[dict]] = {name: [] for name in SETTINGS}
    tables: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            for name, extra in SETTINGS.items():
                out = Path(tmp) / f"{i}-{len(runs[name])}-{'perloc' if not extra else 'glibc'}"
                t0 = time.strftime("%H:%M:%S")
                r = _run(command, out, extra)
                runs[name].append(r)
                print(f"{t0} {name:27s} CPU {r['user'] + r['sys']:7.1f} s (system "
                      f"{r['sys']:5.1f}), wall {r['wall']:6.1f} s, {r['faults']:>10,} page "
                      f"faults, largest process {r['peak_mb']:,.0f} MB", flush=True)
                tables.setdefault(name, _tables(out))
    med = {name: {k: statistics.median(r[k] for r in rs) for k in rs[0]}
           for name, rs in runs.items()}
    (peer, peer_m), (_, ours) = med.items()
    print(f"\n`perloc {args.command}`, median of {args.repeat}: CPU {_cpu(ours):.1f} s against "
          f"{_cpu(peer_m):.1f} s with {peer}: {_cpu(peer_m) / _cpu(ours):.2f}x less CPU; wall "
          f"{ours['wall']:.1f} s against {peer_m['wall']:.1f} s "
          f"({peer_m['wall'] / ours['wall']:.2f}x); page faults {ours['faults']:,.0f} against "
          f"{peer_m['faults']:,.0f}; largest process {ours['peak_mb']:,.0f} MB against "
          f"{peer_m['peak_mb']:,.0f} MB")
    same = len(set(map(tuple, tables.values()))) == 1
    print(f"results tables: {'the same' if same else 'DIFFERENT'} "
          f"({len(next(iter(tables.values())))} table lines)")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
