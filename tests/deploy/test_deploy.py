"""deploy/ as docs/deploy.md uses it: the unit verifies, the configs load, the install script runs."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

DEPLOY = ROOT / "deploy"
VENV_PANTILT = Path(sys.executable).with_name("pantilt")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_unit_file_passes_systemd_analyze_verify(tmp_path):
    unit = tmp_path / "pantilt.service"
    # verify checks that ExecStart exists: point it at this checkout's CLI
    unit.write_text((DEPLOY / "pantilt.service").read_text().replace("/opt/pantilt/bin/pantilt", str(VENV_PANTILT)))
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in r.stderr.splitlines() if "pantilt.service" in line]
    assert r.returncode == 0 and not complaints, r.stderr


def test_unit_file_is_hardened_as_documented():
    text = (DEPLOY / "pantilt.service").read_text()
    for line in ("User=pantilt", "SupplementaryGroups=dialout", "Restart=on-failure", "ProtectSystem=strict",
                 "NoNewPrivileges=yes", "ReadWritePaths=/var/lib/pantilt"):
        assert line in text


@pytest.mark.parametrize("name", ["flir-ptu.toml", "pelco-bus.toml"])
def test_example_configs_load(name):
    from pantilt_service.config_file import load_config
    config = load_config(DEPLOY / "config" / name)
    assert config.heads
    if name == "pelco-bus.toml":
        a, b = config.heads
        assert a.port == b.port and a.address != b.address and a.protocol == b.protocol == "pelco-d"


def test_udev_rule_lines_are_well_formed():
    rules = [l for l in (DEPLOY / "99-pantilt-serial.rules").read_text().splitlines()
             if l.strip() and not l.startswith("#")]
    assert rules
    for rule in rules:
        assert 'SUBSYSTEM=="tty"' in rule and "SYMLINK+=" in rule and 'GROUP="dialout"' in rule


@pytest.mark.slow
def test_install_script_stages_a_working_install(tmp_path):
    # PIP_COMPILE=0 is --no-compile (pip reads PIP_NO_COMPILE=1 as "compile"): byte-compiling every installed
    # file, scipy's and numpy's thousands, was most of this test's CPU, and nothing here depends on it
    env = dict(os.environ, DESTDIR=str(tmp_path / "root"), NO_SYSTEM="1", PIP_DISABLE_PIP_VERSION_CHECK="1",
               PIP_COMPILE="0")
    r = subprocess.run(["bash", str(DEPLOY / "install.sh"), "--config", str(DEPLOY / "config" / "pelco-bus.toml")],
                       capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "config ok: mast-east, mast-west" in r.stdout
    root = tmp_path / "root"
    pantilt = root / "opt" / "pantilt" / "bin" / "pantilt"
    help_text = subprocess.run([str(pantilt), "--help"], capture_output=True, text=True, timeout=60).stdout
    for command in ("serve", "demo", "calibrate", "point", "move", "status", "sim"):
        assert command in help_text
    unit = root / "etc" / "systemd" / "system" / "pantilt.service"
    assert str(pantilt) in unit.read_text()
    if shutil.which("systemd-analyze"):
        v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        assert v.returncode == 0, v.stderr
    assert (root / "etc" / "pantilt" / "pantilt.toml").read_text() == (DEPLOY / "config" / "pelco-bus.toml").read_text()
    # `pantilt demo` runs on the example rigs: they must be installed with the package, not only in the checkout
    rigs = list((root / "opt" / "pantilt" / "lib").glob("python3*/site-packages/drivers/sim/rigs/ptu-d46.toml"))
    assert rigs, "drivers/sim/rigs/*.toml missing from the installed package"


def test_package_data_ships_the_demo_rigs():
    # a non-editable install (deploy/install.sh) has only what package-data lists; `pantilt demo` loads these
    import fnmatch
    import tomllib
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    rigs = sorted((ROOT / "drivers" / "sim" / "rigs").glob("*.toml"))
    assert rigs
    for rig in rigs:
        rel = rig.relative_to(ROOT / "drivers" / "sim").as_posix()
        assert any(fnmatch.fnmatch(rel, pattern) for pattern in data.get("drivers.sim", [])), rel


def test_nginx_site_uses_only_directives_debian_12_knows():
    # Debian 12 ships nginx 1.22: `http2 on;` (1.25.1+) is an unknown directive there, so `nginx -t` fails.
    text = (DEPLOY / "nginx-pantilt.conf").read_text()
    directives = [line.split("#")[0].strip() for line in text.splitlines()]
    assert "http2 on;" not in directives
    assert "listen 443 ssl http2;" in directives


@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx is not installed")
def test_nginx_site_passes_nginx_t(tmp_path):
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=pantilt",
                    "-keyout", str(tmp_path / "k.key"), "-out", str(tmp_path / "c.pem")],
                   check=True, capture_output=True, timeout=60)
    site = ((DEPLOY / "nginx-pantilt.conf").read_text()
            .replace("/etc/ssl/certs/pantilt.example.org.pem", str(tmp_path / "c.pem"))
            .replace("/etc/ssl/private/pantilt.example.org.key", str(tmp_path / "k.key")))
    (tmp_path / "site.conf").write_text(site)
    (tmp_path / "nginx.conf").write_text(f"pid {tmp_path}/nginx.pid;\nerror_log {tmp_path}/error.log;\nevents {{}}\n"
                                         f"http {{ access_log off; include {tmp_path}/site.conf; }}\n")
    r = subprocess.run(["nginx", "-t", "-c", str(tmp_path / "nginx.conf"), "-p", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
