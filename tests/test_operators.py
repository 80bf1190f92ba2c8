import numpy as np
import pytest

from solvers.sem.geometry import lobed_mesh
from solvers.sem.mesh import box_mesh
from solvers.sem.operators import Operators


@pytest.fixture(scope="module")
def box_ops():
    return Operators(box_mesh((4.0, 2.0, 3.0), (3, 2, 2), 5, ratio=(1, 0.5, 0.5)))


@pytest.fixture(scope="module")
def lobed_ops():
    return Operators(lobed_mesh(N=5))


def test_mass_and_stiffness_on_polynomials(box_ops):
    ops = box_ops
    x, y, z = ops.free_coordinates()
    # u vanishing on the walls y = +-1, z = +-1.5: integral of grad u . grad u exactly
    u = (1 - y**2) * (2.25 - z**2)
    Au = ops.stiffness(u)
    val = np.sum(u * Au)
    # exact: L1 * [ int (2y)^2 dy * int (2.25-z^2)^2 dz + int (1-y^2)^2 dy * int (2z)^2 dz ]
    iy1, iz1 = 8 / 3, 2 * (2.25**2 * 1.5 - 2 * 2.25 * 1.5**3 / 3 + 1.5**5 / 5)
    iy2, iz2 = 16 / 15, 4 * 2 * 1.5**3 / 3
    assert abs(val - 4.0 * (iy1 * iz1 + iy2 * iz2)) < 1e-10 * val
    assert abs(np.sum(ops.mass_local) - 24.0) < 1e-12  # B on free nodes omits the walls


@pytest.mark.parametrize("which", ["box_ops", "lobed_ops"])
def test_divergence_adjoint_and_constant_nullspace(which, request):
    ops = request.getfixturevalue(which)
    rng = np.random.default_rng(1)
    u = rng.standard_normal((3, *ops.shape_u))
    p = rng.standard_normal(ops.shape_p)
    assert abs(np.sum(p * ops.divergence(u)) - np.sum(u * ops.divergence_T(p))) < 1e-10
    # D^T 1 = 0: exact integration makes constants the pressure null space on curved meshes
    assert np.abs(ops.divergence_T(np.ones(ops.shape_p))).max() < 1e-12


def test_gradient_vorticity_strain_exact(box_ops):
    ops = box_ops
    # a no-slip shear field, exactly representable: u1 = (1 - y^2)(2.25 - z^2)
    u = ops.zeros_u()
    _, y, z = ops.free_coordinates()
    u[0] = (1 - y**2) * (2.25 - z**2)
    x, y, z = ops.coordinates_local()
    g = ops.velocity_gradient(u)
    assert np.abs(g[0, 0]).max() < 1e-12
    assert np.abs(g[0, 1] + 2 * y * (2.25 - z**2)).max() < 1e-11
    assert np.abs(g[0, 2] + 2 * z * (1 - y**2)).max() < 1e-11
    assert np.abs(g[1:]).max() == 0
    w = ops.vorticity(u)
    assert np.abs(w[1] - g[0, 2]).max() < 1e-14 and np.abs(w[2] + g[0, 1]).max() < 1e-14
    s = ops.strain_rate(u)
    assert np.abs(s[0, 1] - 0.5 * g[0, 1]).max() < 1e-14
    np.testing.assert_array_equal(s, np.swapaxes(s, 0, 1))


def test_gradient_of_smooth_field_all_periodic():
    ops = Operators(box_mesh((2 * np.pi,) * 3, (2, 2, 2), 10, periodic=(True,) * 3))
    u = ops.interpolate_free(lambda x, y, z: np.stack([np.sin(x) * np.cos(z), np.cos(y),
                                                       np.sin(x + z)]))
    g = ops.velocity_gradient(u)
    x, y, z = ops.coordinates_local()
    assert np.abs(g[0, 0] - np.cos(x) * np.cos(z)).max() < 1e-5
    assert np.abs(g[0, 2] + np.sin(x) * np.sin(z)).max() < 1e-5
    assert np.abs(g[1, 1] + np.sin(y)).max() < 1e-5
    assert np.abs(g[2, 0] - np.cos(x + z)).max() < 1e-5
    w = ops.vorticity(u)
    assert np.abs(w[1] - (-np.sin(x) * np.sin(z) - np.cos(x + z))).max() < 1e-5


def test_flux_of_uniform_stream(box_ops):
    ops = box_ops
    u = ops.zeros_u()
    u[0] = 1.0  # wall nodes carry zero: compare the two flux definitions instead
    Qv = ops.flux_volume(u)
    Qs = [ops.flux_section(u, c) for c in (0.0, 0.7, 1.333, 2.0, 3.9)]
    assert np.ptp(Qs) < 1e-12 * abs(Qv)
    assert abs(Qs[0] - Qv) < 1e-12 * abs(Qv)


def test_numba_convective_load_matches_numpy(lobed_ops):
    """The fused kernel (gather, convection, quadrature, scatter) against the numpy reference
    of the convection term, assembled, for one field and for a stack."""
    ops = lobed_ops
    rng = np.random.default_rng(3)
    u = rng.standard_normal((2, 3, *ops.shape_u))
    ul = ops.to_local(u[0])
    ref, speed = ops.advection_local(ul)
    Nc, smax = ops.convective_load(u[0])
    assert np.abs(Nc + ops.assemble(ref)).max() < 1e-10 * np.abs(ops.assemble(ref)).max()
    assert abs(smax - speed.max()) < 1e-12 * smax
    Ncb, smaxb = ops.convective_load(u)
    assert np.array_equal(Ncb[0], Nc) and smaxb[0] == smax and smaxb.shape == (2,)
    # and against the gradient: (u . grad) u_i = u_j d_j u_i
    g = ops.gradient_local(ul)
    adv = np.einsum("jeabkc,ijeabkc->ieabkc", ul, g)
    assert np.abs(ops.assemble(adv) + Nc).max() < 1e-9 * np.abs(Nc).max()


@pytest.mark.parametrize("shape, out", [((3, 6, 5, 4), (6, 4, 3)),  # Kyz formed: 240 entries
                                        ((2, 3, 40, 30), (3, 20, 10))])  # too large: 3 factors
def test_kron3_equals_the_three_factor_products(shape, out):
    """``Kron3`` (the x2-x3 factors as one Kronecker matrix where it is small) applies the same
    operator as ``kron3_apply``; a large cross-section keeps the separate factors (its
    Kronecker matrix would be 4.3 MB here), so the memory of the solvers stays that of the
    1D factors."""
    from solvers.sem.kernels import KRON_MAX_ENTRIES, Kron3, kron3_apply

    rng = np.random.default_rng(5)
    F = rng.standard_normal(shape)
    Ax, Ay, Az = (rng.standard_normal((n, o)) for n, o in zip(shape[1:], out))
    k = Kron3(Ax, Ay, Az)
    assert (k.Kyz is None) == (shape[2] * shape[3] * out[1] * out[2] > KRON_MAX_ENTRIES)
    ref = kron3_apply(F, Ax, Ay, Az)
    assert np.abs(k(F) - ref).max() < 1e-13 * np.abs(ref).max()
