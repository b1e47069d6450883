# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 - The jamming transition (Majmudar et al., PRL 2007, Fig. 2-4 and Table S-I)
#
# Frictionless soft disks (jax-md, FIRE minimisation, neighbour lists) are decompressed in
# small steps of packing fraction from a jammed state; the jamming point of each sample is
# found by bisection. The *same* analysis code that runs on photographs
# (`photojax.analysis`) measures Z (with and without rattlers), the pressure P and fits the
# power laws `Z - Zc = a (phi - phi_c)^beta` and `P = b (phi - phi_c)^psi`.

# %%
import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from photojax import analysis as an  # noqa: E402
from photojax import jamming as jm  # noqa: E402
from photojax.plot import jamming_figures  # noqa: E402

SMALL = os.environ.get("PHOTOJAX_SMALL", "0") == "1"
N, SEEDS, NFINE = (64, (0,), 8) if SMALL else (512, (0, 1), 16)

# %% [markdown]
# ## Simulate: decompression protocol, O'Hern-style bisection of phi_c

# %%
sweeps = jm.run_ensemble(N, dist="poly", potential="harmonic", seeds=SEEDS,
                         offsets=jm.default_offsets(NFINE, 1e-5, 1e-2), phi_max=0.86)
df = jm.observables_table(sweeps)
print("phi_c per seed:", [round(s.phi_c, 5) for s in sweeps])
df[["seed", "phi", "dphi", "Z", "Z_nr", "P", "P_cauchy", "rattler_fraction", "converged"]].head(12)

# %% [markdown]
# ## Power laws, Henkes-Chakraborty, rattlers (all fits through `photojax.inverse.lsq`)

# %%
summary = jm.fit_summary(df, dphi_min=5e-5)
for key in ("Z_without_rattlers", "Z_with_rattlers", "P", "henkes_chakraborty", "rattler_decay"):
    r = summary[key]
    print(f"{key:20s} ok={r['ok']}  " + "  ".join(f"{k}={v:.4g}" for k, v in r["params"].items() if v is not None))

# %% [markdown]
# ## Figures like the paper's Fig. 2 (log-log Z - Zc, P), Fig. 3 (overlap, P, Z) and Fig. 4 (P vs Z)

# %%
out = tempfile.mkdtemp()
paths = jamming_figures(df, summary, out, prefix="nb04")
for p in paths:
    img = plt.imread(p)
    plt.figure(figsize=(9, 4))
    plt.imshow(img)
    plt.axis("off")
plt.show()

# %% [markdown]
# ## Table S-I: phi_c scanned, Zc and beta fitted with 95 % intervals and RMSE

# %%
pcm = summary["phi_c"]["mean"]
jam = df.converged & (df.dphi > 0)
scan = an.phi_c_scan(df.dphi[jam] + pcm, df.Z_nr[jam], df.Z[jam], pcm + np.array([-2e-4, -1e-4, 0.0]))
print(an.table_markdown(scan))
