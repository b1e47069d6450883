"""Synthetic scenes for tests, benchmarks, examples and the demo (host side, numpy).

* :mod:`~photojax.synthetic.forces`: random balanced, compressive, Coulomb-admissible forces
  (one disk, or a Newton's-third-law network);
* :mod:`~photojax.synthetic.scenes`: solver test scenes (disks on a grid, one disk, a lattice);
* :mod:`~photojax.synthetic.packing`: dense soft-disk packings and their contacts;
* :mod:`~photojax.synthetic.camera`: the packing and camera specifications of a photograph;
* :mod:`~photojax.synthetic.photo`: a synthetic photograph of a packing with its truth;
* :mod:`~photojax.synthetic.evaluate`: a pipeline result compared with that truth.
"""
from photojax.synthetic.camera import Camera, PackingSpec
from photojax.synthetic.evaluate import contact_key, match_frame, truth_contacts
from photojax.synthetic.forces import (friction_limit_forces, network_forces, random_balanced_forces, random_betas,
                                       rim_fringes_to_scale, sample_balanced)
from photojax.synthetic.packing import packing_contacts, soft_disk_packing
from photojax.synthetic.photo import PackingFrame, disk_coverage, packing_frame
from photojax.synthetic.scenes import DiskDraw, grid_of_disks, lattice_frame, random_frame, single_disk_scene

__all__ = ["Camera", "DiskDraw", "PackingFrame", "PackingSpec", "contact_key", "disk_coverage", "friction_limit_forces",
           "grid_of_disks", "lattice_frame", "match_frame", "network_forces", "packing_contacts", "packing_frame",
           "random_balanced_forces", "random_betas", "random_frame", "rim_fringes_to_scale", "sample_balanced",
           "single_disk_scene", "soft_disk_packing", "truth_contacts"]
