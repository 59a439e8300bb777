"""The one-hot -> logit map, its two levels, softmax and the refiner's propagation rule."""

from __future__ import annotations

import numpy as np
import pytest

from diffssc_runtime.errors import InputError
from diffssc_runtime.logits import labels_to_logits, logit_levels, softmax
from diffssc_runtime.refinement import propagate

C = 20


def test_logit_map_recovers_the_smoothed_distribution() -> None:
    labels = np.array([0, 3, 19, 3])
    logits = labels_to_logits(labels, C, smoothing=0.1)  # [4, C]
    assert logits.shape == (4, C) and logits.dtype == np.float32
    expect = 0.1 / C + 0.9 * np.eye(C)[labels]  # label smoothing by hand
    np.testing.assert_allclose(softmax(logits), expect, rtol=0, atol=1e-6)
    assert logits[1, 3] == pytest.approx(np.log(0.905)) and logits[1, 0] == pytest.approx(np.log(0.005))
    centred = labels_to_logits(labels, C, smoothing=0.1, center=True)
    np.testing.assert_allclose(centred.mean(axis=1), 0.0, atol=1e-6)
    np.testing.assert_allclose(softmax(centred), softmax(logits), atol=1e-7)
    with pytest.raises(InputError, match="lie in"):
        labels_to_logits(np.array([20]), C)
    with pytest.raises(InputError, match="smoothing"):
        labels_to_logits(labels, C, smoothing=0.0)


@pytest.mark.parametrize("center", [False, True])
def test_levels_are_the_two_values_of_the_map(center: bool) -> None:
    l_on, l_off = logit_levels(C, 0.2, center)
    row = labels_to_logits(np.array([7]), C, 0.2, center)[0]
    assert set(np.unique(row).tolist()) == {np.float32(l_on), np.float32(l_off)}
    assert row[7] == np.float32(l_on)
    if not center:
        assert (l_on, l_off) == (np.log(0.8 + 0.2 / C), np.log(0.2 / C))


def test_softmax_is_stable_for_large_logits() -> None:
    p = softmax(np.array([[1000.0, 1000.0, -1000.0]]))
    np.testing.assert_allclose(p, [[0.5, 0.5, 0.0]])


def test_propagate_numpy_and_torch_agree() -> None:
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    xyz, probs, off = rng.normal(size=(5, 3)), softmax(rng.normal(size=(5, 4))), rng.normal(size=(5, 3, 3))
    pts, p = propagate(xyz, probs, off)
    assert pts.shape == (15, 3) and p.shape == (15, 4)
    np.testing.assert_array_equal(pts[3 * 2 + 1], xyz[2] + off[2, 1])  # row i k + j = offset j of point i
    np.testing.assert_array_equal(p[3 * 2 + 1], probs[2])
    tp, tprob = propagate(torch.from_numpy(xyz), torch.from_numpy(probs), torch.from_numpy(off))
    np.testing.assert_array_equal(tp.numpy(), pts)
    np.testing.assert_array_equal(tprob.numpy(), p)
