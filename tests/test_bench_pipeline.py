"""tools/bench_pipeline.py's sampling: the CPU seconds of a process tree, children
included, counted once."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from bench_pipeline import tree_sample  # noqa: E402

BURN = "import time\nt = time.process_time()\nwhile time.process_time() - t < {s}: pass\ntime.sleep(30)\n"


def test_the_cpu_of_a_tree_counts_its_children_once():
    # a parent that burns 0.4 s of CPU, then starts a child that burns 0.6 s; both then sleep
    parent_code = (BURN.format(s=0.4).replace("time.sleep(30)\n", "")
                   + "import subprocess, sys\n"
                   + f"subprocess.Popen([sys.executable, '-c', {BURN.format(s=0.6)!r}])\n"
                   + "time.sleep(30)\n")
    proc = subprocess.Popen([sys.executable, "-c", parent_code])
    try:
        root = psutil.Process(proc.pid)
        seen, total = {}, 0.0
        deadline = time.time() + 20
        while time.time() < deadline:
            rss, cpu = tree_sample(root, seen)
            total += cpu
            if len(rss) == 2 and total >= 1.0:
                break
            time.sleep(0.05)
        assert len(rss) == 2 and all(v > 0 for v in rss.values())
        time.sleep(0.3)  # both asleep now: the next samples add (almost) nothing
        _, later = tree_sample(root, seen)
        assert 1.0 <= total + later < 1.4
        assert later < 0.1
    finally:
        for p in psutil.Process(proc.pid).children(recursive=True):
            p.kill()
        proc.kill()
        proc.wait()
