"""``cds sweep``: specs checked before anything runs, trials on Ray, rows kept through errors, kills and resumes."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from cds_service.experiments.sweep import SweepError, parse_spec, read_rows, run_sweep, trial_key, write_rows
from cds_service.experiments.sweep_report import report, wilson

pytest.importorskip("ray")
pytest.importorskip("pyarrow")


def _spec(**blocks):
    head = {"name": "t", "seeds": 2, "modes": ["coupled"]}
    return {"sweep": head | blocks.pop("sweep", {}), **blocks}


# -- the spec ------------------------------------------------------------------------------------


def test_a_grid_expands_to_every_combination_in_every_mode_and_seed():
    spec = parse_spec(
        _spec(
            sweep={"modes": ["coupled", "clocked"], "seeds": 3},
            grid=[{"scenario": "target_jump", "onset_m": [0.02, 0.05], "jump_m": [0.04, 0.07, 0.1]}],
        )
    )
    tasks = spec.tasks()
    assert len(tasks) == 2 * 3 * 2 * 3
    assert len({t["key"] for t in tasks}) == len(tasks)
    assert {t["params"]["onset_m"] for t in tasks} == {0.02, 0.05}
    assert {t["mode"] for t in tasks} == {"coupled", "clocked"}


def test_random_draws_are_reproducible_and_inside_their_bounds():
    data = _spec(random=[{"scenario": "falling_object", "draws": 5, "flight_s": {"low": 0.8, "high": 1.3}}])
    a, b = parse_spec(data).tasks(), parse_spec(data).tasks()
    flights = [t["params"]["flight_s"] for t in a]
    assert flights == [t["params"]["flight_s"] for t in b]
    assert len(set(flights)) == 5 and all(0.8 <= f <= 1.3 for f in flights)


def test_the_service_keys_become_service_overrides():
    spec = parse_spec(_spec(grid=[{"scenario": "reach", "speed_scale": [0.5, 1.5], "alpha": 2.0, "beta": 1.0}]))
    over = [t["overrides"] for t in spec.tasks()]
    assert {o["service.speed_scale"] for o in over} == {0.5, 1.5}
    assert all(o["service.gains"] == [2.0, 1.0] for o in over)


def test_a_spec_names_its_robot_and_every_trial_runs_it():
    spec = parse_spec(_spec(sweep={"robot": "panda"}, grid=[{"scenario": "reach"}]))
    assert all(t["overrides"] == {"robot.profile": "panda"} for t in spec.tasks())
    default = parse_spec(_spec(grid=[{"scenario": "reach"}])).tasks()[0]
    panda = spec.tasks()[0]
    assert "robot.profile" not in default["overrides"]
    assert panda["key"] != default["key"]  # a robot's rows never stand for another's in a resumed file
    # the default robot's keys are the ones written before robots were named: resumed files still match
    assert default["key"] == trial_key({k: v for k, v in panda.items() if k != "robot"})
    with pytest.raises(SweepError, match=r"\[sweep\] robot = 'nao': no robot profile 'nao'"):
        parse_spec(_spec(sweep={"robot": "nao"}, grid=[{"scenario": "reach"}]))


def test_a_trial_key_depends_on_its_settings_and_seed_only():
    t = {"scenario": "reach", "mode": "coupled", "seed": 3, "settings": {"onset_m": 0.1}, "label": "a"}
    assert trial_key(t) == trial_key(t | {"label": "b"})
    assert trial_key(t) != trial_key(t | {"seed": 4})
    assert trial_key(t) != trial_key(t | {"settings": {"onset_m": 0.11}})


@pytest.mark.parametrize(
    ("data", "names"),
    [
        (_spec(grid=[{"scenario": "reach", "speed": [1.0]}]), "speed"),
        (_spec(grid=[{"scenario": "target_jump", "onset_m": [0.02, 0.9]}]), "onset_m"),
        (_spec(grid=[{"scenario": "target_jump", "jump_m": []}]), "jump_m"),
        (_spec(grid=[{"scenario": "reach", "speed_scale": 9.0}]), "speed_scale"),
        (_spec(grid=[{"scenario": "reach", "alpha": 2.0}]), "alpha"),
        (_spec(grid=[{"scenario": "reach", "alpha": -1.0, "beta": 1.0}]), "alpha"),
        (_spec(grid=[{"scenario": "swim"}]), "scenario"),
        (_spec(sweep={"seeds": 0}, grid=[{"scenario": "reach"}]), "seeds"),
        (_spec(sweep={"modes": ["fast"]}, grid=[{"scenario": "reach"}]), "modes"),
        (_spec(sweep={"colour": 1}, grid=[{"scenario": "reach"}]), "colour"),
        (_spec(), "grid"),
        (_spec(grid=[{"scenario": "reach", "draws": 3}]), "draws"),
        (_spec(grid=[{"scenario": "reach", "onset_m": {"low": 0.1, "high": 0.2}}]), "onset_m"),
    ],
)
def test_a_bad_spec_is_refused_naming_the_key(data, names):
    with pytest.raises(SweepError, match=names):
        parse_spec(data)


def test_cli_refuses_a_bad_spec_before_anything_runs(tmp_path, capsys):
    from cds_service.cli import main

    spec = tmp_path / "bad.toml"
    spec.write_text('[sweep]\nseeds = 2\n[[grid]]\nscenario = "target_jump"\nonset_m = [0.02, 0.7]\n')
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--model", str(tmp_path / "none.json")]) == 2
    assert "onset_m" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "none.json").exists()


# -- results -------------------------------------------------------------------------------------


def test_rows_round_trip_through_parquet_with_nested_values(tmp_path):
    rows = [
        {"key": "a", "success": True, "params": {"onset_m": 0.1}, "trace": [1.0, None], "speed": [0.2, 0.3]},
        {"key": "b", "success": False, "error": "boom", "c": 1.5, "trace": None},
        {"key": "c", "success": True, "trace": [None, 2.0, 3.0]},  # a padded trace after a plain one
    ]
    path = tmp_path / "r.parquet"
    write_rows(path, rows)
    back = read_rows(path)
    assert [r["key"] for r in back] == ["a", "b", "c"]
    assert [r["trace"] for r in back] == [[1.0, None], None, [None, 2.0, 3.0]]
    assert json.loads(back[0]["params"]) == {"onset_m": 0.1}
    assert back[0]["speed"] == [0.2, 0.3] and back[1]["error"] == "boom" and back[0]["error"] is None
    assert not path.with_name(path.name + ".tmp").exists()


def test_a_results_file_that_cannot_be_read_is_refused_and_left_as_it_is(tmp_path):
    from cds_service.errors import CDSError

    results = tmp_path / "trials.parquet"
    results.write_bytes(b"not parquet")
    spec = parse_spec(_spec(grid=[{"scenario": "reach"}]))
    with pytest.raises(CDSError, match="not a readable results file"):
        run_sweep(spec, results, {}, resume=True, progress=False)
    assert results.read_bytes() == b"not parquet"
    with pytest.raises(CDSError, match="no results file"):
        report(tmp_path / "missing.parquet", tmp_path / "rep")


def test_wilson_intervals():
    lo, hi = wilson(10, 20)
    assert lo < 0.5 < hi and hi - lo < 0.45
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == pytest.approx(1.0)
    assert wilson(0, 0) == (0.0, 1.0)


def test_a_trial_gives_the_same_row_whatever_its_worker_ran_before(grasp_set_data):
    """A trial is a function of its task: the resume keys and the cluster's scheduling rely on it."""
    from cds_service.experiments.trial import TrialWorker

    def task(scenario, seed):
        return {"scenario": scenario, "mode": "coupled", "seed": seed, "params": {}, "overrides": {}}

    figures = ("success", "premature_closure", "first_contact_s", "reopen_rad")
    worker = TrialWorker(grasp_set_data)
    try:
        first = worker.run(task("held_hand", 1001))["row"]
        worker.run(task("reach", 1000))  # another trial, another object: it grasps, lifts and holds
        again = worker.run(task("held_hand", 1001))["row"]
    finally:
        worker.close()
    assert first["error"] is None and again["error"] is None
    assert {k: again[k] for k in figures} == {k: first[k] for k in figures}
    # The end of the reach is read from the service's status, which can arrive over Zenoh a tick
    # earlier or later on a loaded machine (docs/decisions.md): the grasp's time within that tick,
    # and the lift that starts from it within a millimetre (CI: 4.76 against 4.77 s, 0.06 mm).
    assert again["converged_s"] == pytest.approx(first["converged_s"], abs=0.01 + 1e-9)
    assert again["lifted_m"] == pytest.approx(first["lifted_m"], abs=1e-3)


# -- on Ray ----------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def grasp_set_data(small_grasp_set):
    return small_grasp_set.to_dict()


def test_a_killed_worker_costs_only_its_trial_and_a_trial_that_raises_is_a_row(ray_driver, grasp_set_data):
    """One worker process is killed by its pid mid-trial: that trial runs again on its restarted actor.

    A trial that raises (an unknown grasp) comes back as a row with its error; the rest run.
    """
    from cds_service.experiments.trial import run_trials

    # The raising trial first: it returns at once, so whichever worker finishes a real trial
    # first is given the last one, and is killed in the middle of it.
    tasks = [{"scenario": "reach", "mode": "coupled", "seed": 1000, "params": {"grasp": "no_such_grasp"}}]
    tasks += [{"scenario": "reach", "mode": "coupled", "seed": 1000 + k, "params": {}} for k in range(3)]
    seen, killed = {}, None
    for i, row, _ in run_trials(grasp_set_data, tasks):
        seen[i] = row
        if killed is None and row["error"] is None:
            killed = row["pid"]
            time.sleep(0.5)
            os.kill(killed, signal.SIGKILL)
    assert sorted(seen) == list(range(4))
    assert "grasp" in seen[0]["error"]
    assert all(seen[i]["error"] is None for i in (1, 2, 3)), [r["error"] for r in seen.values()]
    assert all(r["node_id"] and r["pid"] != os.getpid() for r in seen.values())
    assert len({r["pid"] for r in seen.values()}) >= 3  # two workers and the one restarted in place of the killed one


def test_a_sweep_interrupted_resumes_without_running_a_finished_trial_again(ray_driver, grasp_set_data, tmp_path):
    spec = parse_spec(
        _spec(sweep={"seeds": [1000, 1001]}, grid=[{"scenario": "reach", "grasp": ["pinch", "power_palm_down"]}])
    )
    results = tmp_path / "trials.parquet"

    class Stop(Exception):
        pass

    def stop_after_two(row):
        if len(read_rows(results)) >= 2:
            raise Stop

    with pytest.raises(Stop):
        run_sweep(spec, results, grasp_set_data, progress=False, on_row=stop_after_two)
    first = {r["key"]: r["finished_unix_s"] for r in read_rows(results)}
    assert len(first) == 2
    with pytest.raises(SweepError, match="resume"):
        run_sweep(spec, results, grasp_set_data, progress=False)
    rows = run_sweep(spec, results, grasp_set_data, resume=True, progress=False)
    again = {r["key"]: r["finished_unix_s"] for r in read_rows(results)}
    assert len(rows) == len(again) == 4 == len(spec.tasks())
    assert {k: again[k] for k in first} == first  # the finished trials kept, not run again
    report(results, tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| grasp | coupled |" in text and text.count("/2 [") == 2


def test_the_report_plots_each_axis_and_a_heat_map_for_two(tmp_path):
    rows = [
        {"label": "jump", "scenario": "target_jump", "mode": m, "seed": s, "sweep": "t", "key": f"{m}{o}{j}{s}",
         "settings": json.dumps({"onset_m": o, "jump_m": j}), "success": (m == "coupled") or s == 0,
         "reopen_rad": 0.08 if m == "coupled" else 0.0, "error": None}
        for m in ("coupled", "clocked") for o in (0.02, 0.1) for j in (0.04, 0.07) for s in range(4)
    ]  # fmt: skip
    write_rows(tmp_path / "r.parquet", rows)
    files = report(tmp_path / "r.parquet", tmp_path / "rep")
    names = sorted(p.name for p in files)
    assert names == ["jump_jump_m.png", "jump_onset_m.png", "jump_onset_m_jump_m.png", "overview.png", "report.md"]
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "| 0.02 | 0.04 | 4/4 [51-100 %]; re-opened 4 | 1/4 [5-70 %]; re-opened 0 |" in text


def test_a_report_sets_each_cell_beside_an_earlier_report_of_its_own(tmp_path):
    """``--against``: the earlier run's counts are read back from its report.md, cell by cell."""

    def rows(wins: dict) -> list[dict]:
        return [
            {"label": "jump", "scenario": "target_jump", "mode": m, "seed": s, "sweep": "t", "key": f"{m}{o}{s}",
             "settings": json.dumps({"onset_m": o}), "success": s < wins[(m, o)], "reopen_rad": 0.0, "error": None}
            for m in ("coupled", "clocked") for o in (0.02, 0.1) for s in range(20)
        ]  # fmt: skip

    before = {("coupled", 0.02): 18, ("coupled", 0.1): 20, ("clocked", 0.02): 10, ("clocked", 0.1): 12}
    write_rows(tmp_path / "a.parquet", rows(before))
    report(tmp_path / "a.parquet", tmp_path / "a")
    now = before | {("coupled", 0.02): 17, ("clocked", 0.1): 2}  # one cell moved far, one within its interval
    write_rows(tmp_path / "b.parquet", rows(now))
    report(tmp_path / "b.parquet", tmp_path / "b", earlier=tmp_path / "a" / "report.md")
    text = (tmp_path / "b" / "report.md").read_text()
    assert "of 4 cells both runs have, the present rate lies inside the earlier Wilson interval in 3" in text
    assert "| jump | onset_m=0.02 | coupled | 18/20 [70-97 %] | 17/20 [64-95 %] | yes | yes |" in text
    assert "| jump | onset_m=0.1 | clocked | 12/20 [39-78 %] | 2/20 [3-30 %] | **no** | **no** |" in text
    with pytest.raises(SweepError, match="not a sweep report"):
        report(tmp_path / "b.parquet", tmp_path / "c", earlier=tmp_path / "a.parquet")


def _cds(*args) -> list[str]:
    return [sys.executable, "-m", "cds_service", *args]


def _spec_file(path, model, seeds: int):
    path.write_text(
        f'[sweep]\nname = "{path.stem}"\nseeds = {seeds}\nseed_base = 1000\nmodes = ["coupled"]\n'
        f'model = "{model}"\n[[grid]]\nscenario = "reach"\ngrasp = ["pinch", "power_palm_down"]\n'
    )
    return path


def test_a_sweep_on_a_two_node_cluster_survives_a_killed_driver_and_resumes(
    tmp_path, small_grasp_set_path, ray_cluster
):
    """The session's cluster: a head with one CPU and a second node with one, as ``ray start`` makes them.

    The driver is killed with two trials done and two under way; the file it leaves is
    readable, and ``--resume`` runs only the two that did not finish, one actor a node (so
    the rows name both nodes, whichever ran the first two).
    """
    spec = _spec_file(tmp_path / "k.toml", small_grasp_set_path, seeds=2)
    out = tmp_path / "out"
    results = out / "trials.parquet"
    sweep = _cds("sweep", str(spec), "--out", str(out), "--address", ray_cluster.address)
    proc = subprocess.Popen(sweep, env=ray_cluster.env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and len(read_rows(results)) < 2:
            assert proc.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)  # the driver, with its two trials under way
    finally:
        proc.wait(30)
    kept = {r["key"]: r["finished_unix_s"] for r in read_rows(results)}
    assert 2 <= len(kept) < 4
    done = subprocess.run([*sweep, "--resume"], env=ray_cluster.env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = read_rows(results)
    assert len(rows) == 4 and len({r["key"] for r in rows}) == 4 and all(r["error"] is None for r in rows)
    assert {r["key"]: r["finished_unix_s"] for r in rows if r["key"] in kept} == kept
    assert len({r["node_id"] for r in rows}) == 2
    assert {r["hostname"] for r in rows} == {socket.gethostname()}  # two nodes, one machine


def test_refused_trials_are_counted_apart_from_the_cells_trials_and_failures():
    from cds_service.experiments.demo import summarise
    from cds_service.experiments.sweep_report import cells, failures, format_markdown

    def row(seed, success, refused=False):
        return {"label": "late", "scenario": "target_jump", "mode": "coupled", "seed": seed, "settings": "{}",
                "success": success, "error": None, "refused": refused, "premature_closure": False,
                "note": "the jump was refused: r_thumb_2_link within 2.0 mm of the new place" if refused else "",
                "coupled": True}  # fmt: skip

    rows = [row(1, True), row(2, False), row(3, False, refused=True), row(4, False, refused=True)]
    (c,) = cells(rows, ()).values()
    assert (c["successes"], c["n"], c["refused"]) == (1, 2, 2)
    assert "1/2 [" in format_markdown(rows) and "; 2 refused" in format_markdown(rows)
    assert "refused" not in failures(rows) and "not held 1" in failures(rows)
    cell = summarise(rows)["target_jump"]["coupled"]
    assert (cell["successes"], cell["trials"], cell["refused"]) == (1, 2, 2)
    only = summarise([row(3, False, refused=True)])["target_jump"]["coupled"]  # every trial refused
    assert (only["trials"], only["refused"]) == (0, 1)
    assert "| - (1 refused) |" in format_markdown([row(3, False, refused=True)])


def test_the_failure_table_names_the_link_that_first_touched_a_lost_object():
    from cds_service.experiments.sweep_report import failures

    def row(seed, note, link, success=False):
        return {"label": "defaults", "scenario": "target_jump", "mode": "coupled", "seed": seed,
                "settings": "{}", "success": success, "error": None, "note": note,
                "first_contact_link": link, "premature_closure": False}  # fmt: skip

    text = failures([
        row(1, "the object fell off its stand", "r_thumb_2_link"),
        row(2, "the object fell off its stand", "r_thumb_2_link"),
        row(3, "the object fell off its stand", "r_hand"),
        row(4, "the hand stalled short of the object", "r_index_3"),  # not lost: the note alone
        row(5, "", "r_hand", success=True),
    ])  # fmt: skip
    assert "the object fell off its stand (first touched by r_thumb_2_link) 2" in text
    assert "the object fell off its stand (first touched by r_hand) 1" in text
    assert "the hand stalled short of the object 1" in text and "r_index_3" not in text


def test_the_caption_gives_the_overviews_figures_and_leaves_the_rest_of_the_file(tmp_path):
    """``--caption FILE``: the overview's pooled counts go between the file's markers, nothing else changes."""
    from cds_service.experiments.sweep_report import CAPTION_MARKERS

    rows = [
        {"label": "jump", "scenario": "target_jump", "mode": m, "seed": s, "sweep": "t", "key": f"{m}{o}{j}{s}",
         "settings": json.dumps({"onset_m": o, "jump_m": j}), "success": m == "coupled" or (s == 0 and o == 0.1),
         "refused": m == "coupled" and o == 0.02 and j == 0.04 and s == 3, "reopen_rad": 0.0, "error": None}
        for m in ("coupled", "clocked") for o in (0.02, 0.1) for j in (0.04, 0.07) for s in range(4)
    ]  # fmt: skip
    write_rows(tmp_path / "r.parquet", rows)
    begin, end = CAPTION_MARKERS
    readme = tmp_path / "README.md"
    readme.write_text(f"# Title\n\n![map](overview.png)\n\n{begin}\nold figures\n{end}\n\nMore text.\n")
    files = report(tmp_path / "r.parquet", tmp_path / "rep", caption_file=readme)
    assert readme in files
    text = readme.read_text()
    assert text.startswith("# Title\n\n![map](overview.png)\n\n" + begin + "\n") and text.endswith(
        end + "\n\nMore text.\n"
    )
    assert "old figures" not in text
    line = "- **jump**, at onset_m = 0.02, 0.1 (pooled over jump_m): coupled 7/7, 8/8 (1 refused); clocked 0/8, 2/8."
    assert line in text
    broken = tmp_path / "broken.md"
    broken.write_text(f"{begin}\nno end marker\n")
    with pytest.raises(SweepError, match="must hold"):
        report(tmp_path / "r.parquet", tmp_path / "rep2", caption_file=broken)
    assert broken.read_text() == f"{begin}\nno end marker\n" and not (tmp_path / "rep2").exists()


def test_the_readmes_caption_holds_the_figures_of_the_shipped_report():
    """The README's caption under the map is what ``cds sweep report --caption`` writes from docs/sweeps-paper."""
    import re
    from pathlib import Path

    from cds_service.experiments.sweep_report import CAPTION_MARKERS, read_report

    root = Path(__file__).resolve().parents[1]
    begin, end = CAPTION_MARKERS
    block = (root / "README.md").read_text().split(begin)[1].split(end)[0]
    table = read_report(root / "docs" / "sweeps-paper" / "report.md")
    lines = [ln for ln in block.splitlines() if ln.startswith("- **")]
    assert lines, "the README has no caption lines between its markers"
    for ln in lines:
        label, axis, values = re.match(r"- \*\*(\S+)\*\*, at (\S+) = ([^(:]+)", ln).groups()
        for mode, counts in re.findall(r"(coupled|uncoupled|clocked) ((?:[\d/-]+(?:, )?)+)", ln):
            for value, shown in zip(values.strip().split(", "), counts.split(", "), strict=True):
                pooled = [
                    c
                    for (lb, m, cell), c in table.items()
                    if lb == label and m == mode and f"{axis}={value}" in cell.split()
                ]
                assert shown == f"{sum(s for s, _ in pooled)}/{sum(n for _, n in pooled)}", (ln, mode, value)
