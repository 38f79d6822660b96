"""Fixtures for the dashboard's browser tests: the real service on the real simulator, and
headless Debian Chromium driven by Playwright (never a downloaded browser).

One simulator + service per module (starting them is cheap, a calibration run is not),
with tokens for the three roles so access control is on, as in a real deployment.
"""

from __future__ import annotations

import contextlib
import pathlib
import shutil

import pytest

from tests.harness import Harness, wait_for

ROOT = pathlib.Path(__file__).resolve().parents[2]
RIG = ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml"
PELCO_RIG = ROOT / "drivers" / "sim" / "rigs" / "pelco-d.toml"
SCREENSHOTS = ROOT / "docs" / "screenshots"
MAX_SCREENSHOT_BYTES = 280_000

TOKENS = {
    "viewer": "viewer-token-0123456789",
    "operator": "operator-token-0123456789",
    "admin": "admin-token-0123456789abc",
}

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Running:
    """The simulators (``rigs``: head id -> rig file) and the service, on the shared harness
    (tests/harness.py): uvicorn on 127.0.0.1, port 0, in a thread."""

    def __init__(self, tmp: pathlib.Path, tokens: dict[str, str] | None = TOKENS,
                 rigs: dict[str, pathlib.Path] | None = None):
        rigs = rigs or {"ptu1": RIG, "pelco1": PELCO_RIG}
        self.harness = Harness(tmp)
        sims = [self.harness.sim(rig=rig) for rig in rigs.values()]
        self.tokens = tokens or {}
        self.stack = self.harness.stack(sims=sims, ids=list(rigs), tokens={t: r for r, t in self.tokens.items()},
                                        wait=False)
        self.sims = {head_id: s.sim for head_id, s in zip(rigs, sims)}
        self.sim = self.sims[next(iter(rigs))]   # the head the tests drive
        self.config, self.app, self.server = self.stack.config, self.stack.live.app, self.stack.live.server
        self.port, self.url = self.stack.live.port, self.stack.url
        self.wait_connected()

    def client(self, role: str | None = "admin"):
        import httpx
        headers = {"Authorization": f"Bearer {self.tokens[role]}"} if role and self.tokens else {}
        return httpx.Client(base_url=self.url + "/api/v1", headers=headers, timeout=10)

    def wait_connected(self, timeout: float = 15.0) -> None:
        """Every head connected and idle, as its REST view says."""
        with self.client() as c:
            for head_id in self.sims:
                def ready():
                    r = c.get(f"/heads/{head_id}")
                    return r.status_code == 200 and r.json()["connected"] and r.json()["move_status"] == "IDLE"
                wait_for(ready, timeout, step=0.05, what=f"head {head_id} connected")

    def true_steps(self) -> tuple[float, float]:
        """The simulated head's true position (steps, float) now."""
        return self.sim.head.steps()

    def close(self) -> None:
        self.harness.close()


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    running = Running(tmp_path_factory.mktemp("dashboard"))
    yield running
    running.close()


# one browser per module, not per session: Playwright's sync API keeps an event loop running in the
# worker's thread while it is open, and a later module of the same xdist worker that calls asyncio.run()
# (the core's and ONVIF's tests) would fail on it
@pytest.fixture(scope="module")
def browser():
    with launched_chromium() as b:
        yield b


@contextlib.contextmanager
def launched_chromium():
    """Debian's chromium under Playwright: every browser test's one way to start it."""
    path = chromium_path()
    if path is None:
        pytest.fail("Debian's chromium is missing: run `apt-get install -y chromium` (make test does it as root)")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A dashboard tab with its console errors collected."""

    def __init__(self, browser, service: Running, role: str | None = "admin", width=1440, height=900):
        self.context = browser.new_context(viewport={"width": width, "height": height}, device_scale_factor=1)
        if role:
            token = service.tokens[role]
            self.context.add_init_script(f"sessionStorage.setItem('pantilt.token', {token!r});")
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.service = service

    def open(self, hash_: str = "operate"):
        self.page.goto(f"{self.service.url}/#{hash_}")
        self.page.wait_for_selector("#head-ptu1")
        self.page.wait_for_function("document.getElementById('pan-deg').textContent !== '—'")
        return self.page

    def screenshot(self, name: str, **kw):
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        path = SCREENSHOTS / f"{name}.png"
        self.page.screenshot(path=str(path), **kw)
        if path.stat().st_size > MAX_SCREENSHOT_BYTES:
            # the simulated camera's sensor noise defeats PNG; a 256-colour palette keeps it small
            from PIL import Image
            with Image.open(path) as im:
                im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
        return path

    def close(self):
        self.context.close()


@pytest.fixture
def page_factory(browser, service):
    pages = []

    def make(role="admin", **kw):
        p = Page(browser, service, role, **kw)
        pages.append(p)
        return p
    yield make
    for p in pages:
        p.close()
