import pytest

from solvers.validation import duct_case, slit_case


@pytest.mark.parametrize("march", [False, True])
def test_slit_poiseuille(march):
    r = slit_case(march=march)
    assert r["max_rel_error"] < 1e-6
    assert r["divergence_rel"] < 1e-9


def test_duct_6x4_steady():
    r = duct_case(N=8, elements=(1, 7, 6), ratio=0.25)
    assert r["max_rel_error"] < 1e-6  # measured 1.06e-7


def test_duct_6x4_time_marched():
    r = duct_case(N=8, elements=(1, 7, 6), ratio=0.25, march=True)
    assert r["max_rel_error"] < 1e-6


def test_duct_7x7_steady():
    r = duct_case(N=8, elements=(1, 7, 7), ratio=0.25, W2=7.0, W3=7.0)
    assert r["max_rel_error"] < 1e-6


def test_uniform_elements_converge_only_algebraically():
    # the corner singularity: uniform 3 x 2 elements at N = 8 stay near 2.7e-5
    assert duct_case(N=8, elements=(1, 3, 2), ratio=1.0)["max_rel_error"] > 1e-6
