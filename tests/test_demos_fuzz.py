"""Broken demonstration files, made many ways: each refused by name, never a traceback; good ones still learn."""

import dataclasses

import numpy as np
import pytest

from cds_service.demos import DemonstrationError, load_trial, save_trial, scan_demonstrations
from cds_service.demos.generator import generate_trial


def _good(i, grasp="power_palm_down"):
    return generate_trial(grasp, random_state=300 + i, name=f"{grasp}_{i}")


def _arrays(trial):
    return {f.name: getattr(trial, f.name) for f in dataclasses.fields(trial) if f.name != "name"}


def _save_fields(path, fields):
    np.savez(path, **fields)  # as a user's own script would: no check, any dtype or shape


def _broken(rng, good):
    """(kind, writer(path)) pairs: every way a file goes wrong that the loader must name."""
    base = _arrays(good)
    n = len(good.t)

    def variant(**changes):
        return lambda path: _save_fields(path, {**base, **changes})

    def without(key):
        return lambda path: _save_fields(path, {k: v for k, v in base.items() if k != key})

    def truncated(keep):
        def write(path):
            save_trial(path, good)
            path.write_bytes(path.read_bytes()[:keep])

        return write

    size = len(_saved_bytes(good))
    cases = [
        *[(f"truncated to {k} bytes", truncated(k)) for k in (0, 10, 200, 3000, size // 2, size - 20)],
        ("text named .npz", lambda path: path.write_text("hand_pos,fingers\n0,0\n")),
        ("complex positions", variant(hand_pos=base["hand_pos"] + 1j)),
        ("text fingers", variant(fingers=base["fingers"].astype(str))),
        ("boolean times", variant(t=base["t"] > 0)),
        ("object array", variant(hand_quat=np.array([None] * n, dtype=object))),
        ("positions of 1e300 m", variant(hand_pos=base["hand_pos"] * 1e300)),
        (f"positions in mm ({rng.integers(2, 9)})", variant(hand_pos=base["hand_pos"] * 1000.0)),
        ("fingers in degrees", variant(fingers=np.degrees(base["fingers"]))),
        ("times in ms", variant(t=base["t"] * 1000.0)),
        ("a 3 m object", variant(object_size=np.array(3.0))),
        ("inf", variant(target_pos=np.where(np.arange(n)[:, None] == n // 2, np.inf, base["target_pos"]))),
        ("2 coordinates", variant(hand_pos=base["hand_pos"][:, :2])),
        ("8 fingers", variant(fingers=base["fingers"][:, :8])),
        ("t as a matrix", variant(t=base["t"][:, None])),
        ("grasp as an array", variant(grasp=np.array(["pinch", "pinch"]))),
        ("complex object size", variant(object_size=np.array(0.05 + 1j))),
        ("short fingers", variant(fingers=base["fingers"][:-3])),
        ("missing target", without("target_pos")),
        (
            "nothing moves",
            variant(
                hand_pos=np.repeat(base["hand_pos"][:1], n, 0),
                fingers=np.repeat(base["fingers"][:1], n, 0),
                target_pos=np.repeat(base["hand_pos"][:1], n, 0),
            ),
        ),
        (
            "reversed",
            variant(**{k: base[k][::-1] for k in ("hand_pos", "hand_quat", "fingers", "target_pos", "target_quat")}),
        ),
    ]
    return cases


def _saved_bytes(trial) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **_arrays(trial))
    return buf.getvalue()


@pytest.mark.filterwarnings("error")  # a ComplexWarning (or any other) would be a defect too
def test_every_broken_trial_is_refused_by_name_and_the_good_ones_are_kept(tmp_path):
    rng = np.random.default_rng(11)
    good = _good(0)
    folder = tmp_path / "demos"
    folder.mkdir()
    kinds = {}
    for k, (kind, write) in enumerate(_broken(rng, good)):
        path = folder / f"bad_{k:02d}.npz"
        write(path)
        kinds[path.name] = kind
        with pytest.raises(DemonstrationError) as info:
            load_trial(path)
        assert str(info.value).count(path.name) >= 1, (kind, str(info.value))
    for i in range(3):
        save_trial(folder / f"good_{i}.npz", _good(i))
    trials, bad = scan_demonstrations(folder)
    assert sorted(t.name for t in trials) == [f"good_{i}.npz" for i in range(3)]
    assert set(bad) == set(kinds), set(kinds) ^ set(bad)
    assert all(all(p.startswith(name) for p in problems) for name, problems in bad.items())


def test_cds_learn_refuses_a_folder_with_a_bad_file_and_skips_it_when_asked(tmp_path, capsys):
    from cds_service.cli import main

    folder = tmp_path / "demos"
    folder.mkdir()
    for i in range(4):  # one grasp, enough samples for its models
        save_trial(folder / f"power_palm_down_{i}.npz", _good(i))
    save_trial(folder / "zz_bad.npz", _good(5))
    (folder / "zz_bad.npz").write_bytes((folder / "zz_bad.npz").read_bytes()[:3000])
    out = tmp_path / "gs.json"
    assert main(["learn", str(folder), "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "zz_bad.npz: cannot be read as an NPZ trial" in err and "Traceback" not in err and not out.exists()
    assert main(["learn", str(folder), "--out", str(out), "--skip-bad"]) == 0
    printed = capsys.readouterr().out
    assert "skipped zz_bad.npz: cannot be read as an NPZ trial" in printed and out.exists()
    assert "alpha/beta: not fitted, no perturbed trial to fit them on: the default gains" in printed
