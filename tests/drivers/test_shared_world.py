"""Several simulated heads in one world: rig files that share the board agree on where it is.

ptu-d46.toml and pelco-d-side.toml place their bases in the same board frame. Each simulator serves its
camera over HTTP; the board corners both images show, triangulated with the two rigs' truths, land on
the board's own corner coordinates: the two simulated worlds are one.
"""

import io

import httpx
import numpy as np
from PIL import Image

from calibration import synthetic_heads as sh
from calibration import head_views as hv
from calibration import triangulation as tr
from calibration.board import detect
from drivers.sim.rig import load_rig
from drivers.sim.simulator import Simulator
from tests.conftest import RIGS

PAIR = ("ptu-d46.toml", "pelco-d-side.toml")


def test_the_example_rigs_share_one_board():
    rigs = [load_rig(p) for p in sorted(RIGS.glob("*.toml"))]
    assert len(rigs) >= 3
    assert all(r.board == rigs[0].board for r in rigs)


def test_two_simulators_see_the_board_where_the_world_puts_it():
    rigs = [load_rig(RIGS / name) for name in PAIR]
    sims = [Simulator(r) for r in rigs]
    try:
        images = []
        for s in sims:
            host, port = s.start_camera("127.0.0.1", 0)
            r = httpx.get(f"http://{host}:{port}/snapshot.png", timeout=30)
            assert r.status_code == 200
            images.append(np.asarray(Image.open(io.BytesIO(r.content)).convert("L")))
        steps = [np.array(s.head.steps(0.0), float) for s in sims]
    finally:
        for s in sims:
            s.close()
    models = [r.model() for r in rigs]
    centres = [sh.camera_centre_world(m, *st) for m, st in zip(models, steps)]
    assert np.linalg.norm(centres[0] - centres[1]) > 1.0          # a real baseline, not one viewpoint

    dets = [detect(img, rigs[0].board) for img in images]
    common, ia, ib = np.intersect1d(dets[0].ids, dets[1].ids, return_indices=True)
    assert len(common) >= 30
    pixels = np.stack([dets[0].pixels.reshape(-1, 2)[ia], dets[1].pixels.reshape(-1, 2)[ib]], axis=1)
    views = [hv.View(n, m, 0.2) for n, m in zip(PAIR, models)]
    pts = tr.triangulate_points(views, pixels, np.stack(steps))
    truth = dets[0].object_points.reshape(-1, 3)[ia]
    err = np.linalg.norm(pts.world - truth, axis=1)
    # corners found to ~0.01 px at ~2 m over a 1.3 m baseline: a tenth of a millimetre (seen: 0.08 mm, max 1 mm)
    assert np.median(err) < 5e-4 and err.max() < 2e-3, (np.median(err), err.max())
    assert np.median(np.linalg.norm(pts.residuals, axis=2)) < 0.3
    # while a world shifted by 2 cm in one of the rigs shows at once (the corners come out ~2 cm off)
    moved = models[1].copy(T_base_world=models[1].T_base_world @ np.array(
        [[1, 0, 0, 0.02], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    off = tr.triangulate_points([views[0], hv.View(PAIR[1], moved, 0.2)], pixels, np.stack(steps))
    assert np.median(np.linalg.norm(off.world - truth, axis=1)) > 0.015
