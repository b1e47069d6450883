"""Forward-model throughput: ``photojax.forward.render`` for 1, 100 and 1200 disks (R = 40 px, 4-6
contacts), float32 and float64, compile time separate from run time.

Writes ``benchmarks/results/forward.json``. Usage: ``python benchmarks/forward.py [--quick]``.

Pixel-contact evaluations = (in-disk pixels) x (active contacts of that disk), summed over
disks; the crop's corners outside the disk are computed but not counted; masked (padding)
contacts are not computed (disks are grouped by contact count). FLOPs are counted by hand for what the kernel evaluates (see ``bench_render``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from photojax.forward.render import disk_pixels, render  # noqa: E402
from photojax.scene import Optics  # noqa: E402
from photojax.synthetic import grid_of_disks  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
PEAK_FLOPS = {"float32": 2 * 2.6e9 * 64, "float64": 2 * 2.6e9 * 32}  # 2 cores, AVX-512, 2 FMA units


def bench_render(n, dtype, repeats, supersample=1):
    rng = np.random.default_rng(0)
    shape, disks, contacts, forces = grid_of_disks(rng, n, radius=40.0, kmin=4, kmax=6)
    optics = Optics(f_sigma=140.0, m_per_px=0.007 / 160)
    pix = disk_pixels(disks, shape)
    n_px = pix.valid.sum(1)
    pc = int((n_px * contacts.mask.sum(1)).sum())
    t0 = time.perf_counter()
    img = render(shape, disks, contacts, forces, optics, dtype=dtype, supersample=supersample)
    img.block_until_ready()
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        render(shape, disks, contacts, forces, optics, dtype=dtype, supersample=supersample).block_until_ready()
        times.append(time.perf_counter() - t0)
    # device part only (one compiled kernel: all loops over disks and the paste), no host checks
    from photojax.forward.render import _Options, _render_inputs, _render_jit
    data, spec = _render_inputs(tuple(shape), (disks, contacts, forces, optics), _Options(supersample=supersample), dtype)
    compiled = _render_jit.lower(data, spec=spec).compile()
    # XLA's cost analysis does not multiply through the loops over disks: count by hand what
    # is evaluated (the whole (S, S) crop, each disk's active contacts): 21 flops per
    # pixel-contact (difference, |d|^2, reciprocal, dot, weight, 3 products, 3 sums) and ~45
    # per pixel (inside test, principal difference, sqrt, reduced cos polynomial, I0, bg).
    S = 2 * spec.half + 1
    flops = float(np.sum(S * S * supersample**2 * (21 * contacts.mask.sum(1) + 45)))
    kt = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        compiled(data).block_until_ready()
        kt.append(time.perf_counter() - t0)
    run = float(np.median(times))
    krun = float(np.median(kt))
    dt = jnp.dtype(dtype).name
    return {
        "n_disks": n, "dtype": dt, "supersample": supersample, "image_shape": list(shape),
        "pixel_contacts": pc * supersample**2, "pixels_in_disks": int(n_px.sum()),
        "evaluated_pixel_contacts": int(np.sum((2 * spec.half + 1) ** 2 * contacts.mask.sum(1))) * supersample**2,
        "first_call_s": t_first, "compile_s_approx": max(t_first - run, 0.0), "run_s": run, "kernel_s": krun,
        "run_s_min": float(np.min(times)), "kernel_s_min": float(np.min(kt)),
        "pixel_contacts_per_s": pc * supersample**2 / run, "kernel_pixel_contacts_per_s": pc * supersample**2 / krun,
        "ns_per_pixel_contact_one_core_equiv": 2 * krun / (pc * supersample**2) * 1e9,
        "xla_flops": flops, "kernel_gflops_per_s": flops / krun / 1e9,
        "fraction_of_peak": flops / krun / PEAK_FLOPS[dt],
    }


def bench_pepe():
    """pepe's numba forward model on the same disk (if pepe-granular is installed)."""
    try:
        import sys
        import types

        import cv2

        if not hasattr(cv2, "dnn_superres"):
            cv2.dnn_superres = types.SimpleNamespace(DnnSuperResImpl_create=lambda: None)
            sys.modules["cv2.dnn_superres"] = cv2.dnn_superres
        from pepe.simulate import genSyntheticResponse
    except Exception as e:  # noqa: BLE001
        return {"available": False, "reason": f"{type(e).__name__}: {e}"}
    R = 40
    forces = np.array([0.3, 0.3, 0.3, 0.3])
    alphas = np.zeros(4)
    betas = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2])
    args = (forces, alphas, betas, 140.0 * 0.007 / 160 / 0.007, R, 0.007 / 160 * 0 + 0.007 / 160)
    try:
        genSyntheticResponse(forces, alphas, betas, 140.0, R, 0.007 / 160, imageSize=(2 * R + 1, 2 * R + 1))
    except Exception:
        try:
            genSyntheticResponse(forces, alphas, betas, 140.0, R, 0.007 / 160)
        except Exception as e:  # noqa: BLE001
            return {"available": False, "reason": f"call failed: {e}", "args": str(args)}
    t = []
    for _ in range(5):
        t0 = time.perf_counter()
        try:
            genSyntheticResponse(forces, alphas, betas, 140.0, R, 0.007 / 160, imageSize=(2 * R + 1, 2 * R + 1))
        except TypeError:
            genSyntheticResponse(forces, alphas, betas, 140.0, R, 0.007 / 160)
        t.append(time.perf_counter() - t0)
    pc = np.pi * R**2 * 4
    s = float(np.median(t))
    return {"available": True, "s_per_disk": s, "ns_per_pixel_contact": s / pc * 1e9, "R": R, "contacts": 4}


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    sizes = [1, 100] if args.quick else [1, 100, 1200]
    rep = 3 if args.quick else 9
    rows = []
    for dtype in (jnp.float32, jnp.float64):
        for n in sizes:
            r = bench_render(n, dtype, rep)
            rows.append(r)
            print(f"{r['dtype']:8s} N={n:5d}  run {r['run_s']*1e3:8.2f} ms  kernel {r['kernel_s']*1e3:8.2f} ms  "
                  f"{r['pixel_contacts_per_s']/1e9:6.3f} G px-contact/s (kernel {r['kernel_pixel_contacts_per_s']/1e9:6.3f})"
                  f"  compile ~{r['compile_s_approx']:.2f} s  {r['fraction_of_peak']*100:5.1f} % of peak")
    pepe = bench_pepe()
    print("pepe:", pepe)
    OUT.mkdir(exist_ok=True)
    res = {"benchmark": "forward", "machine": {"cpu": platform.processor() or platform.machine(),
                                                "cores": os.cpu_count(), "jax": jax.__version__,
                                                "backend": jax.default_backend(),
                                                "device": str(jax.devices()[0])},
           "peak_flops_assumed": PEAK_FLOPS, "results": rows, "pepe": pepe}
    tag = ("" if jax.default_backend() == "cpu" else f"_{jax.default_backend()}") + ("_quick" if args.quick else "")
    (OUT / f"forward{tag}.json").write_text(json.dumps(res, indent=2))
    print("wrote", OUT / f"forward{tag}.json")


if __name__ == "__main__":
    main()
