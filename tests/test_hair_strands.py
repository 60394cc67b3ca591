"""The Strands container: views, selection with per-point extras, and its consistency checks."""

import numpy as np
import pytest

from physhead_mi.hair.resample import point_index
from physhead_mi.hair.strands import Strands


def test01_views_and_selection(rng):
    parts = [rng.normal(size=(c, 3)) for c in (3, 1, 4, 2)]
    P = 10
    s = Strands.from_list(parts, colors=np.arange(3 * P).reshape(P, 3) / 30,
                          thickness=np.arange(P) * 1e-5)
    assert len(s) == s.strand_count == 4 and list(s.offsets) == [0, 3, 4, 8, 10]
    np.testing.assert_allclose(s.roots, [p[0] for p in parts], rtol=1e-6)
    assert [len(a) for a in s.as_list()] == [3, 1, 4, 2] and not s.is_dense
    np.testing.assert_allclose(s.per_point("thickness")[2], np.arange(4, 8) * 1e-5, rtol=1e-6)
    sub = s.select(np.array([2, 0]))                        # order kept as asked
    assert list(sub.counts) == [4, 3]
    np.testing.assert_allclose(sub.points, np.concatenate([parts[2], parts[0]]), rtol=1e-6)
    np.testing.assert_allclose(sub.thickness, np.r_[np.arange(4, 8), np.arange(0, 3)] * 1e-5, rtol=1e-6)
    np.testing.assert_allclose(sub.colors[:, 0], np.r_[12, 15, 18, 21, 0, 3, 6] / 30, rtol=1e-6)
    mask = s.select(np.array([False, True, False, True]))
    assert list(mask.counts) == [1, 2]
    np.testing.assert_array_equal(point_index(s.offsets, s.counts, np.array([3, 1])), [8, 9, 3])
    with pytest.raises(ValueError, match=r"strands have 1…4 points; resample first"):
        s.dense()


def test02_consistency_checks():
    with pytest.raises(ValueError, match="counts sum to 5 but there are 4 points"):
        Strands(np.zeros((4, 3)), [2, 3])
    with pytest.raises(ValueError, match="colors has 3 entries for 4 points"):
        Strands(np.zeros((4, 3)), [4], colors=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="negative point counts"):
        Strands(np.zeros((0, 3)), [1, -1])
    with pytest.raises(ValueError, match=r"expected \[m, n, 3\]"):
        Strands.from_dense(np.zeros((4, 3)))
    d = Strands.from_dense(np.ones((2, 5, 3)))
    assert d.is_dense and d.dense().shape == (2, 5, 3) and d.points.dtype == np.float32
    assert Strands.from_list([]).dense().shape == (0, 0, 3)
