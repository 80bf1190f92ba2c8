import numpy as np

from solvers.sem.mesh import box_mesh
from solvers.sem.operators import Operators
from solvers.vtk import write_vtk


def test_vtk_file_structure(tmp_path):
    ops = Operators(box_mesh((2.0, 2.0, 2.0), (2, 1, 1), 2))
    x, y, z = ops.free_coordinates()
    u = np.stack([1 - y**2, 0 * y, 0 * y])
    f = tmp_path / "flow.vtk"
    write_vtk(str(f), ops, u, scalars={"speed": np.abs(u[0])})
    text = f.read_text().splitlines()
    assert text[0].startswith("# vtk DataFile") and text[3] == "DATASET UNSTRUCTURED_GRID"
    npts = int(text[4].split()[1])
    assert npts == 2 * 27  # 2 elements x (N+1)^3 points
    cells = [line for line in text if line.startswith("CELLS")][0].split()
    assert int(cells[1]) == 2 * 8  # N^3 sub-hexahedra per element
    assert "VECTORS velocity double" in text and "SCALARS speed double 1" in text
    try:  # read back with meshio where available
        import meshio
    except ImportError:
        return
    m = meshio.read(str(f))
    assert m.points.shape == (npts, 3)
