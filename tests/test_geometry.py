import numpy as np
import pytest

from solvers.sem.geometry import lobed_area, lobed_mesh


@pytest.mark.parametrize("N", [6, 8])
def test_lobed_volume_exact(N):
    m = lobed_mesh(N=N)
    exact = lobed_area(19.0, 6.0, [(9.5, 2.25, 3.5), (9.5, -2.25, 3.5)]) * 4.0
    assert abs(m.volume / exact - 1) < 1e-8


def test_lobed_area_formula():
    # one lobe centred on the wall: a half disc is added
    assert abs(lobed_area(20.0, 6.0, [(10.0, 3.0, 2.0)]) - (120 + 2 * np.pi)) < 1e-12


def test_lobed_single_and_offset_cavities():
    m = lobed_mesh(cavities=[(6.0, 2.5, 3.0)], N=6)
    assert abs(m.volume / (m.info["exact_area"] * 4.0) - 1) < 1e-8
    assert m.mesh2d.jac.min() > 0


@pytest.mark.parametrize("cav, match", [
    ([(9.5, 0.0, 1.0)], "does not cross"),
    ([(0.5, 2.25, 3.5)], "must lie inside"),
    ([(9.5, 2.25, -1.0)], "R=-1"),
    ([(6.0, 2.25, 3.5), (9.0, 2.25, 3.5)], "overlap"),
])
def test_lobed_bad_cavities(cav, match):
    with pytest.raises(ValueError, match=match):
        lobed_mesh(cavities=cav, N=4)


def test_wall_distance_box_and_lobed():
    from solvers.sem.geometry import wall_distance
    from solvers.sem.mesh import box_mesh

    box = box_mesh((24.0, 6.0, 4.0), (4, 2, 2), 3)
    d, n = wall_distance(box, np.array([[5.0, 2.5, 0.0], [5.0, 0.0, -1.7], [5.0, 3.5, 0.0]]))
    np.testing.assert_allclose(d, [0.5, 0.3, -0.5])
    np.testing.assert_allclose(n, [[0, -1, 0], [0, 0, 1], [0, -1, 0]])
    lob = lobed_mesh(N=4)
    # inside the upper lobe, 0.5 below its arc; and in the channel next to the lobe
    d, n = wall_distance(lob, np.array([[9.5, 5.25, 0.0], [2.0, 2.0, 0.0]]))
    np.testing.assert_allclose(d, [0.5, 1.0])
    np.testing.assert_allclose(n[0], [0, -1, 0], atol=1e-12)
