"""Long run: 10,000 frames of a 200-character crowd, memory flat.

Every frame is the full CPU update (steering, locomotion, IK and gaze on the 60 nearest,
FK, bone matrices); every 500th frame is also rendered headless (rendering all 10,000
on llvmpipe would take about ten minutes). Memory is the process's resident set (numpy,
Python objects and the GL driver), measured after a warm-up of 1,000 frames and at the
end: growth must stay under 5 %.
"""

from __future__ import annotations

import gc
import time

import numpy as np
import psutil
import pytest

from runtime import GLContext, Renderer
from runtime.population import Population, mannequin_avatar
from runtime.scene import CrowdScene, HeightField, SceneSettings

FRAMES = 10_000
RENDER_EVERY = 500


@pytest.mark.slow
def test_ten_thousand_frames_memory_flat():
    pop = Population.from_avatars([mannequin_avatar(1.65), mannequin_avatar(1.8)], 200, seed=1)
    scene = CrowdScene(pop, SceneSettings(near_count=60, jump_rate=0.05, change_rate=0.1), seed=1,
                       ground=HeightField.hills(amplitude=0.3, extent=30))
    proc = psutil.Process()
    size = (320, 240)
    t0 = time.perf_counter()
    rss = {}
    with GLContext(*size) as gl, Renderer(gl) as r:
        scene.attach(r)
        for f in range(FRAMES):
            cam = scene.default_camera(size)
            scene.update(1 / 30, eye=cam.eye)
            if f % RENDER_EVERY == 0:
                scene.render(r, cam, text=f"frame {f}")
                gl.read_color()
            if f == 1000 or f == FRAMES - 1:
                gc.collect()
                rss[f] = proc.memory_info().rss
        assert r.live_objects > 0
    wall = time.perf_counter() - t0
    growth = rss[FRAMES - 1] / rss[1000] - 1
    pos = scene.crowd.position
    print(f"\nlong run: {FRAMES} frames of {scene.count} characters in {wall:.1f} s "
          f"({1000 * wall / FRAMES:.2f} ms/frame); RSS {rss[1000] / 2**20:.1f} -> {rss[FRAMES - 1] / 2**20:.1f} MiB "
          f"({100 * growth:+.2f} %)")
    assert growth < 0.05
    assert np.isfinite(pos).all() and np.isfinite(scene.loco.heading).all()
    b = scene.crowd.settings.bounds
    assert (pos[:, 0] >= b[0] - 1e-6).all() and (pos[:, 0] <= b[2] + 1e-6).all()
    o = scene.crowd.overlaps()
    assert (o.max() if len(o) else 0.0) < 0.1
    assert scene.crowd.goals_reached.sum() > 0
