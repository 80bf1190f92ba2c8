"""torch is optional: the numpy core never imports it. The one table of what the torch backend
does not step (``solvers.backend.TORCH_CANNOT``) drives the refusals and the documentation: each
refused feature is refused with the table's reason, and docs/gradients.md names each one in its
"What runs on torch" table."""

import pathlib
import re
import subprocess
import sys

import pytest

from solvers.backend import TORCH_CANNOT, get_backend, on_backend, supports

torch = pytest.importorskip("torch")

ROOT = pathlib.Path(__file__).resolve().parent.parent
REFUSED = sorted(k for k in TORCH_CANNOT if k != "threads")  # threads: not a refusal


def test_core_imports_without_torch():
    code = ("import sys; import solvers.backend, solvers.sem, solvers.fcm, micropump_env; "
            "sys.exit(int('torch' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def _build(feature: str):
    from micropump_env.pumps import PeristalticConfig
    from micropump_env.pumps.peristaltic import BatchPeristalticPump
    from solvers.sem import StokesSolver, box_mesh
    from solvers.sem.operators import Operators

    if feature == "stresslet":
        return BatchPeristalticPump(1, PeristalticConfig(case="V", dipole="stresslet"),
                                    backend="torch")
    if feature == "penalty":
        return BatchPeristalticPump(1, PeristalticConfig(case="V", hold="penalty"),
                                    backend="torch")
    if feature == "coupled":
        return BatchPeristalticPump(1, PeristalticConfig(case="II", scheme="coupled"),
                                    backend="torch")
    ops = Operators(box_mesh((4.0, 2.0, 2.0), (2, 2, 2), 4))
    return on_backend(StokesSolver(ops, 1.0, method="pcg"), get_backend("torch"))


@pytest.mark.parametrize("feature", REFUSED)
def test_each_feature_torch_cannot_is_refused_with_the_tables_reason(feature):
    assert not supports(get_backend("torch"), feature)
    assert supports(get_backend("numpy"), feature)
    with pytest.raises(ValueError, match=re.escape(TORCH_CANNOT[feature])):
        _build(feature)


def test_the_docs_name_what_torch_cannot_step():
    text = (ROOT / "docs" / "gradients.md").read_text()
    table = text[text.index("## What runs on torch"):]
    no_row = next(line for line in table.splitlines() if line.rstrip().endswith(
        "numpy runs them) |"))
    for feature in REFUSED:
        assert feature in no_row.lower(), (feature, no_row)
