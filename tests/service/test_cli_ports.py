"""Review finding (H12): every command exits non-zero with a one-line reason (spec section 5), also on a bad port."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def pantilt(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "pantilt_service.cli", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("port", ["99999", "-1"])
def test_serve_and_demo_refuse_a_port_out_of_range_in_one_line(tmp_path, port):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[server]\ndatabase = "{tmp_path / "x.db"}"\n')
    for args in (("serve", "--config", cfg, "--port", port),
                 ("demo", "--port", port, "--database", tmp_path / "d.db")):
        r = pantilt(*args)
        assert r.returncode != 0, (args, r.stdout, r.stderr)
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in r.stderr, (args, r.stderr)
        assert port in err[0] and "port" in err[0], err
