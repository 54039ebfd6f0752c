"""``cds bench kernels``: each kernel learns in a process of its own, and the comparison sees what differs."""

import numpy as np

from cds_service.bench.kernels import compare, format_report, run, within_tolerance
from cds_service.cds.grasp_set import GraspSet


def test_each_kernel_learns_apart_and_the_same_kernel_twice_learns_the_same(tmp_path):
    result = run(tmp_path, ("Prescott", "Prescott"), unperturbed=6, perturbed=0)
    first, again = result["kernels"]
    # What OpenBLAS says it runs (scipy-openblas names the Prescott class "Katmai"), the same both times.
    assert first["ran"] and again["ran"] and first["core"] == again["core"] != ""
    for figures in again["against_reference"].values():  # one kernel, one result: to the last bit
        assert figures["support"]["max"] == figures["box"]["max"] == figures["inference_max"] == 0.0
        assert set(figures["slaves"]) == {"fingers", "orientation"}
        assert all(f["max"] == 0.0 for f in figures["slaves"].values())
    assert result["within_tolerance"] and "within it: yes" in format_report(result)
    text = format_report(result)
    assert (
        f"| Prescott | {first['core']} | (the reference) |" in text
        and (tmp_path / "kernels.md").read_text().strip() == text
    )


def test_the_comparison_measures_a_changed_field(tmp_path, small_grasp_set_path):
    gs = GraspSet.load(small_grasp_set_path)
    data = gs.to_dict()
    name = gs.names[0]
    other = GraspSet.from_dict(data)
    other[name].cds.master.A[...] *= 1.5  # every component's gain half as large again
    other[gs.names[-1]].cds.slave("fingers").dynamics.A[...] *= 2.0  # and the last grasp's finger gains twice
    states = {"master": np.array([[-0.2, 0.05, 0.05], [-0.1, 0.0, 0.02]])}
    support = {g: states | {"fingers": np.full((2, gs[g].final_fingers.size), 0.3)} for g in gs.names}
    figures = compare(gs, other, support)
    assert abs(figures[name]["support"]["median"] - 0.5) < 0.05 and figures[name]["inference_max"] == 0.0
    assert all(f["box"]["max"] == 0.0 for g, f in figures.items() if g != name)
    assert figures[gs.names[-1]]["slaves"]["fingers"]["median"] > 0.5
    assert all(f["slaves"]["fingers"]["max"] == 0.0 for g, f in figures.items() if g != gs.names[-1])
    assert not within_tolerance(figures)


def test_the_demo_counts_side_by_side_say_where_intervals_do_not_overlap():
    cells = {"held_hand / coupled": [20, 20], "target_jump / coupled": [19, 20]}
    result = {
        "robot": "icub", "seed": 0, "perturbed": 48, "tolerance": 1e-6, "within_tolerance": True,
        "reference": "Haswell",
        "kernels": [
            {"kernel": "Haswell", "ran": True, "core": "Haswell", "against_reference": None, "relation": {},
             "demo": {"ran": True, "seeds": [50000, 50019], "cells": cells, "coupled_left_the_table": []}},
            {"kernel": "Prescott", "ran": True, "core": "Katmai", "against_reference": {}, "relation": {},
             "demo": {"ran": True, "seeds": [50000, 50019], "coupled_left_the_table": [50003],
                      "cells": {"held_hand / coupled": [8, 20], "target_jump / coupled": [18, 20]}}},
        ],
    }  # fmt: skip
    text = format_report(result)
    assert "| held_hand / coupled | 20/20 [0.84, 1.00] | 8/20 [0.22, 0.61] | NO |" in text
    assert "| target_jump / coupled | 19/20 [0.76, 0.99] | 18/20 [0.70, 0.97] | yes |" in text
    assert "intervals overlap: 1 of 2" in text and "left the table: Haswell: 0; Prescott: 1" in text
