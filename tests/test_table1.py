import json

from micropump_env.cli import main


def test_table1_default_resolution_meets_tolerances(capsys):
    assert main(["validate", "table1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["torque_component"] == "x3"
    for name in ("particle_1", "particle_2"):
        p = out[name]
        assert abs(p["drag_rel_diff"]) < 0.05  # measured 0.2-0.3 %
        assert abs(p["torque_rel_diff"]) < 0.10  # measured 3.2-3.3 %
        assert abs(p["lift_diff"]) < 0.5 and p["lift"] * p["paper_fcm"]["lift"] > 0
        assert {"drag", "lift", "torque", "drag_rel_diff", "torque_rel_diff"} <= set(p)
    assert out["max_particle_speed"] < 1e-3  # held: the penalty has converged
