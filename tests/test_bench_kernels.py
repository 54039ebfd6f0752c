"""``cds bench kernels``: each kernel learns in a process of its own, and the comparison sees what differs."""

import numpy as np

from cds_service.bench.kernels import compare, format_report, run
from cds_service.cds.grasp_set import GraspSet


def test_each_kernel_learns_apart_and_the_same_kernel_twice_learns_the_same(tmp_path):
    result = run(tmp_path, ("Prescott", "Prescott"), unperturbed=6, perturbed=0)
    first, again = result["kernels"]
    # What OpenBLAS says it runs (scipy-openblas names the Prescott class "Katmai"), the same both times.
    assert first["ran"] and again["ran"] and first["core"] == again["core"] != ""
    for figures in again["against_reference"].values():  # one kernel, one result: to the last bit
        assert figures["support"]["max"] == figures["box"]["max"] == figures["inference_max"] == 0.0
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
    support = {g: np.array([[-0.2, 0.05, 0.05], [-0.1, 0.0, 0.02]]) for g in gs.names}
    figures = compare(gs, other, support)
    assert abs(figures[name]["support"]["median"] - 0.5) < 0.05 and figures[name]["inference_max"] == 0.0
    assert all(f["box"]["max"] == 0.0 for g, f in figures.items() if g != name)
