"""Writes the FFB6D-style LineMOD synthetic frames of rgbd-io's tests:
renders/ape/0.pkl (pickle protocol 2, float64 depth) and fuse/ape/3.pkl (protocol
4, float32 depth), the dict layout of ethnhe/raster_triangle's output that FFB6D's
LineMOD loader reads. Run from this directory: python3 make_ffb6d_pickles.py
(needs numpy). The values are formulas the test recomputes."""
import os
import pickle

import numpy as np

h, w = 6, 8
v, u = np.mgrid[0:h, 0:w]
on = (u >= 2) & (u < 6)
rgb = np.stack([u * 30, v * 40, np.full_like(u, 77)], axis=2).astype(np.uint8)
K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
RT = np.array([[0.0, -1.0, 0.0, 0.05], [1.0, 0.0, 0.0, -0.02], [0.0, 0.0, 1.0, 0.8]])
frames = {
    "renders/ape/0.pkl": (2, {
        "depth": np.where(on, 0.5 + 0.01 * (v * w + u), 0.0),
        "rgb": rgb,
        "mask": (on * 255).astype(np.uint8),
        "K": K,
        "RT": RT,
        "rnd_typ": "render",
    }),
    # Fused: the ape (id 1) and, to its right, the duck (id 9).
    "fuse/ape/3.pkl": (4, {
        "depth": np.where(on | (u >= 6), 0.5 + 0.01 * (v * w + u), 0.0).astype(np.float32),
        "rgb": rgb,
        "mask": np.where(on, 1, np.where(u >= 6, 9, 0)).astype(np.uint8),
        "K": K,
        "RT": RT,
        "rnd_typ": "fuse",
    }),
}
for path, (protocol, data) in frames.items():
    os.makedirs(os.path.dirname(os.path.join("ffb6d_linemod", path)), exist_ok=True)
    with open(os.path.join("ffb6d_linemod", path), "wb") as f:
        pickle.dump(data, f, protocol=protocol)
