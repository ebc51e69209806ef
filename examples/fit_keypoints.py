"""Fit the default body to 3D keypoints, refine with the 2D keypoints, export a mesh.

    .venv/bin/python examples/fit_keypoints.py
"""

import torch

import kama
from kama.io import load_keypoints

data = load_keypoints("src/kama/data/sample_keypoints.json")  # kama26, metres, camera space
body = kama.load_body("anny")  # or kama.load_body("smpl", path="SMPL_NEUTRAL.pkl")
X = torch.as_tensor(data.keypoints, dtype=torch.float32)
uv = torch.as_tensor(data.keypoints2d, dtype=torch.float32)

fit = kama.articulate(X, body=body)  # closed form, all frames at once
print("articulation: mean keypoint residual %.1f mm" % fit.mean_residual_mm().mean())

refined = kama.refine(fit, X, keypoints2d=uv, camera=data.camera, iterations=100)
print("refined:      mean keypoint residual %.1f mm" % refined.mean_residual_mm().mean())

refined.export_mesh("out/example_frame0.glb", frame=0)  # camera coordinates, metres
refined.save("out/example_params.npz")
print("wrote out/example_frame0.glb and out/example_params.npz")
