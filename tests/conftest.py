import atexit
import os
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# each test worker (and the command lines it starts) has a persistent compilation cache of its
# own, new for the run: parallel workers never share one folder (test_runtime checks sharing)
_CACHE = tempfile.mkdtemp(prefix=f"photojax-jax-{os.environ.get('PYTEST_XDIST_WORKER', 'main')}-")
os.environ["PHOTOJAX_CACHE_DIR"] = _CACHE
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture
def real_data():
    """Path to ../shared/data/real; skips the test when it is absent."""
    if not REAL.is_dir():
        pytest.skip("../shared/data/real is absent")
    return REAL


@pytest.fixture(scope="session")
def rgb_packing():
    """Factory ``make(n, r_small, margin_px) -> (frame, rgb)``: a seeded synthetic packing of
    ``n`` disks (about half a fringe, light noise, no blur or vignetting, disks cut by the
    border) and its 16-bit RGB photograph (red: disks, green: fringes)."""
    from photojax.synthetic import Camera, PackingSpec, packing_frame

    def make(n: int, r_small: float, margin_px: float):
        camera = Camera(noise=0.005, blur_sigma_px=0.0, vignetting=0.0, margin_px=margin_px, cut_px=-6.0,
                        dtype=np.float32)
        pf = packing_frame(np.random.default_rng(3), n, packing=PackingSpec(r_small=r_small, phi=0.83),
                           fringes=0.5, camera=camera)
        rgb = np.stack([pf.disk_image, pf.image, np.zeros_like(pf.image)], -1)
        return pf, np.clip(rgb * 65535, 0, 65535).astype(np.uint16)

    return make
