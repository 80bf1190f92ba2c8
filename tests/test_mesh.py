import numpy as np
import pytest

from solvers.sem.mesh import Mesh1D, Mesh2D, box_mesh, graded_breakpoints


def test_box_counts_and_volume():
    m = box_mesh((24.0, 6.0, 4.0), (12, 3, 2), 4)
    assert m.n_elements == 72
    assert m.n_velocity == (12 * 4) * (3 * 4 - 1) * (2 * 4 - 1)
    assert m.n_pressure == 72 * 27
    assert abs(m.volume - 576.0) < 1e-11


def test_all_periodic_box_has_no_walls():
    m = box_mesh((1.0, 2.0, 3.0), (2, 2, 2), 3, periodic=(True, True, True))
    assert m.n_velocity == 6 * 6 * 6


def test_graded_breakpoints_ratio():
    b = graded_breakpoints(-3.0, 3.0, 7, 0.25)
    h = np.diff(b)
    assert abs(b[0] + 3) < 1e-14 and abs(b[-1] - 3) < 1e-14
    assert np.allclose(h[:3] / h[1:4], 0.25) and np.allclose(h, h[::-1])


@pytest.mark.parametrize("kwargs, match", [
    ({"lengths": (0.0, 6.0, 4.0)}, "lengths\\[0\\]"),
    ({"elements": (0, 3, 2)}, "elements\\[0\\]"),
    ({"N": 1}, "N=1"),
])
def test_box_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        box_mesh(**kwargs)


def test_decreasing_breakpoints_rejected():
    with pytest.raises(ValueError, match="element 1 has length"):
        Mesh1D(np.array([0.0, 1.0, 0.5]), 4)


def test_tangled_element_rejected():
    m = box_mesh((4.0, 2.0, 1.0), (2, 2, 1), 4).mesh2d
    X, Y = m.X.copy(), m.Y.copy()
    X[4, 4] = X[-1, 4] + 1.0  # drag the shared vertex of the 4 elements across the domain
    with pytest.raises(ValueError, match="inverted or tangled"):
        Mesh2D(X, Y, 4)


def test_mirror_inverted_element_rejected():
    m = box_mesh((4.0, 2.0, 1.0), (1, 1, 1), 4).mesh2d
    with pytest.raises(ValueError, match="Jacobian"):
        Mesh2D(m.X[::-1].copy(), m.Y, 4)
