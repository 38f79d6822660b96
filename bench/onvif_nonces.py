"""What the ONVIF nonce claim (Store.claim_once, a committed SQLite write off the loop) costs a request.

Two ONVIF apps over the same core and head (the simulated FLIR of tests/onvif/conftest.py): the
device as served (every accepted nonce claimed in the service's database) and the same app whose
claims go nowhere. Sequential GetStatus calls, each with a fresh WS-UsernameToken digest, alternate
between them sample by sample, so both see the same machine load.

    .venv/bin/python bench/onvif_nonces.py [samples]
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class NoClaims:
    def claim_once(self, scope, key, expires) -> bool:
        return True


def main(samples: int = 400) -> None:
    import httpx
    import uvicorn

    from pantilt_service.commands.serve import bind
    from pantilt_service.onvif.app import create_onvif_app
    from pantilt_service.onvif.wsse import User
    from tests.onvif.conftest import USERS, envelope, serving
    with serving(Path(tempfile.mkdtemp())) as start:
        dev = start()
        app = create_onvif_app(dev.control, dev.onvif.device, [User(*u) for u in USERS], nonce_store=NoClaims())
        sock = bind("127.0.0.1", 0)
        srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
        threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True).start()
        while not srv.started:
            time.sleep(0.01)
        body = f"<tptz:GetStatus><tptz:ProfileToken>{dev.head}</tptz:ProfileToken></tptz:GetStatus>"
        urls = {"claimed": f"http://127.0.0.1:{dev.port}/onvif/ptz_service",
                "unclaimed": f"http://127.0.0.1:{sock.getsockname()[1]}/onvif/ptz_service"}
        lat = {k: [] for k in urls}
        with httpx.Client() as c:
            for i in range(samples + 20):
                for k, url in urls.items():
                    data = envelope(body).encode()
                    t0 = time.perf_counter()
                    r = c.post(url, content=data, headers={"Content-Type": "application/soap+xml"})
                    dt = time.perf_counter() - t0
                    assert r.status_code == 200, r.text
                    if i >= 20:   # after the warm-up
                        lat[k].append(dt)
        srv.should_exit = True
    print(f"onvif_nonces: sequential SOAP GetStatus with a fresh digest, {samples} samples each, alternating")
    for k, v in lat.items():
        v.sort()
        print(f"  {k:9s} median {statistics.median(v) * 1e3:6.2f} ms   p90 {v[int(len(v) * 0.9)] * 1e3:6.2f} ms")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 400)
