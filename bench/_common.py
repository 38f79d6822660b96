"""What the service benchmarks share: starting a process and reading its address off its output,
stopping processes, percentiles. Imported by the scripts beside it (``python bench/x.py`` puts
bench/ on sys.path)."""

from __future__ import annotations

import re
import subprocess
import threading
import time


def started(cmd, pattern: str, *, env=None, cwd=None, stdin=None, timeout: float = 60.0):
    """Start ``cmd`` and read its output until a line matches ``pattern``: (process, the match's group 1)."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd,
                            stdin=stdin)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        m = re.search(pattern, line)
        if m:
            drain(proc)
            return proc, m.group(1)
    proc.kill()
    raise RuntimeError(f"{cmd[:4]} did not start")


def drain(proc) -> None:
    """Keep reading ``proc``'s output (its access log), or the pipe fills and the server stalls."""
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()


def stop_all(*procs, timeout: float = 10.0) -> None:
    """Terminate every process (closing its stdin first), then wait for each; kill one that won't stop."""
    for p in procs:
        if p.stdin:
            p.stdin.close()
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()


def pct(values, q: float) -> float:
    """The ``q`` quantile (0..1) of ``values`` by nearest rank; NaN for none."""
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))] if v else float("nan")
