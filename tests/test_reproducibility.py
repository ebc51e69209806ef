"""A frame's fit with `kama fit`'s defaults does not depend on the frames fitted beside it, on
the chunk it falls in or on the thread count, and the same call twice gives the same bits.

The defaults are the articulation with the estimated shape, then the refinement from two
starts with robust terms: two damped solves, a clamp at the shape bounds, the torso maps' and
the two starts' choices on the objective. A batch-dependent kernel used to turn rounding into
0.02 mm between a frame alone and in a batch, and into another minimum (tens of millimetres)
where the choices were near ties; and the solver's held shape model followed the iterate's
in-place updates of the frames still moving once others had stopped, so a frame's steps
depended on which frames had converged beside it (benchmarks/bench_reproducibility.py,
BENCHMARKS.md).
"""

import numpy as np
import pytest
import torch

import kama
from kama.cli import build_parser
from kama.commands.fit import fit_chunk
from kama.eval.data import ONE_CAMERA, one_camera_frames
from kama.io.keypoint_file import KeypointData

pytestmark = pytest.mark.numerics

#: the bar (metres): a frame's keypoints alone and in a batch; the forms of kama.numerics make
#: them bit-identical on the machines measured, and a float32 product could still differ by one
#: rounding step in an entry whose float64 sum lies on a rounding boundary (about once in 1e7
#: entries), which the refinement's damped solves can grow to micrometres, not to this
TOLERANCE_M = 1e-5


@pytest.fixture(scope="module")
def data():
    """12 noisy frames: 2 cm on the 3D keypoints, 5 % missing, 2 px on their projections."""
    body = kama.load_body("anny")
    d = one_camera_frames(12, seed=21, body=body)
    return body, d.keypoints, d.confidence, d.keypoints2d


def _fit(body, kp, conf, uv):
    args = build_parser().parse_args(["fit", "unused.json"])
    data = KeypointData(keypoints=kp, confidence=conf, keypoints2d=uv, camera=ONE_CAMERA)
    return fit_chunk(args, data, body, "kama26", ONE_CAMERA)


@pytest.fixture(scope="module")
def alone(data):
    body, kp, conf, uv = data
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return [_fit(body, kp[i:i + 1], conf[i:i + 1], uv[i:i + 1]) for i in range(len(kp))]
    finally:
        torch.set_num_threads(before)


def test_the_same_call_twice_is_bit_identical(data):
    body, kp, conf, uv = data
    a, b = _fit(body, kp, conf, uv), _fit(body, kp, conf, uv)
    for k in ("pose", "shape", "scale", "translation", "keypoints"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    assert a.extras["start"] == b.extras["start"]


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("size", [12, 5])
def test_a_frame_fits_alike_alone_in_a_batch_and_in_chunks(data, alone, threads, size):
    body, kp, conf, uv = data
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        parts = [_fit(body, kp[i:i + size], conf[i:i + size], uv[i:i + size]) for i in range(0, len(kp), size)]
    finally:
        torch.set_num_threads(before)
    kps = torch.cat([p.keypoints for p in parts])
    starts = [s for p in parts for s in p.extras["start"]]
    for i, one in enumerate(alone):
        assert starts[i] == one.extras["start"][0], i  # the same of the two starts wins
        d = float((kps[i] - one.keypoints[0]).norm(dim=-1).max())
        assert d <= TOLERANCE_M, (i, d)
    # the fits themselves, not only where they put the keypoints
    shapes = torch.cat([p.shape for p in parts])
    assert float((shapes - torch.cat([a.shape for a in alone])).abs().max()) <= 1e-4
    assert np.isfinite(kps.numpy()).all()
