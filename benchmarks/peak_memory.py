"""Wall time and peak memory of a command and every process it starts (Linux).

Samples the summed VmRSS of the command's process tree every 0.2 s (from /proc), so the
worker processes of `racelog replay` or a study count too; `time -v` sees one process.

    .venv/bin/python benchmarks/peak_memory.py .venv/bin/racelog replay RUN --limit 1000 --out D
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path


def tree(pid: int) -> list[int]:
    """The pid and all its descendants."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [pid], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    t0 = time.perf_counter()
    proc = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)
    peak = main_peak = 0
    while proc.poll() is None:
        peak = max(peak, sum(rss_kb(p) for p in tree(proc.pid)))
        main_peak = max(main_peak, rss_kb(proc.pid))
        time.sleep(0.2)
    wall = time.perf_counter() - t0
    print(
        f"wall {wall:.2f} s, peak over the process tree {peak / 1024:.0f} MB "
        f"(the command's own process {main_peak / 1024:.0f} MB), exit code {proc.returncode}"
    )


if __name__ == "__main__":
    main()
