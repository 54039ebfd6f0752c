"""The demonstration format (docs/demonstrations.md): one NPZ file per trial.

Arrays per trial (T samples at a fixed rate, 50 Hz in the paper):

    t            (T,)     time stamps [s], strictly increasing, fixed step
    hand_pos     (T, 3)   hand (palm) position in the world frame [m]
    hand_quat    (T, 4)   hand orientation, unit quaternion (x, y, z, w)
    fingers      (T, 9)   finger motor angles [rad], iCub axes 7..15 (FINGER_MOTORS)
    target_pos   (T, 3)   target (object grasp point) position [m]; jumps at a perturbation
    target_quat  (T, 4)   target orientation (x, y, z, w)
    grasp        ()       grasp label (str), one of the known grasps
    object_size  ()       object width [m]
    perturbed    ()       bool
    onset_time   ()       perturbation onset [s] (NaN when not perturbed)
    new_grasp    ()       grasp label after the onset ("" when unchanged)
    synthetic    ()       bool: True for generated data
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..kinematics.hand_coupling import FINGER_MOTORS, FINGER_RANGES_RAD

__all__ = [
    "FINGER_MOTORS",
    "FINGER_RANGES_RAD",
    "DEFAULT_GRASPS",
    "DemonstrationError",
    "Trial",
    "save_trial",
    "load_trial",
    "load_demonstrations",
]

#: The default grasp set.
DEFAULT_GRASPS = ("power_palm_down", "power_palm_up", "pinch")

_ARRAYS = {
    "t": (1,),
    "hand_pos": (2, 3),
    "hand_quat": (2, 4),
    "fingers": (2, 9),
    "target_pos": (2, 3),
    "target_quat": (2, 4),
}
_SCALARS = ("grasp", "object_size", "perturbed", "onset_time", "new_grasp", "synthetic")


class DemonstrationError(DataError):
    """Demonstration files with problems; ``problems`` lists every one as "file: trial: field: problem"."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        head = f"{len(self.problems)} problem(s) in the demonstrations:"
        super().__init__("\n  ".join([head, *self.problems]))


@dataclass(frozen=True)
class Trial:
    """One reach-and-grasp recording (see the module docstring for units)."""

    name: str
    t: np.ndarray
    hand_pos: np.ndarray
    hand_quat: np.ndarray
    fingers: np.ndarray
    target_pos: np.ndarray
    target_quat: np.ndarray
    grasp: str
    object_size: float
    perturbed: bool = False
    onset_time: float = math.nan
    new_grasp: str = ""
    synthetic: bool = False

    @property
    def n_samples(self) -> int:
        """Number of samples T."""
        return len(self.t)

    @property
    def onset_index(self) -> int | None:
        """Index of the first sample at or after the onset, or None."""
        if not self.perturbed:
            return None
        return int(np.searchsorted(self.t, self.onset_time))


def save_trial(path, trial: Trial) -> Path:
    """Write one trial as NPZ."""
    path = Path(path)
    np.savez(
        path,
        t=trial.t,
        hand_pos=trial.hand_pos,
        hand_quat=trial.hand_quat,
        fingers=trial.fingers,
        target_pos=trial.target_pos,
        target_quat=trial.target_quat,
        grasp=np.array(trial.grasp),
        object_size=np.array(float(trial.object_size)),
        perturbed=np.array(bool(trial.perturbed)),
        onset_time=np.array(float(trial.onset_time)),
        new_grasp=np.array(trial.new_grasp),
        synthetic=np.array(bool(trial.synthetic)),
    )
    return path


def _checked_arrays(data, where: str, problems: list[str]) -> dict[str, np.ndarray]:
    """The time series present, numeric, of the right shape and finite; a problem for each other one."""
    arrays = {}
    for key, shape in _ARRAYS.items():
        if key not in data:
            problems.append(f"{where}: {key}: missing field")
            continue
        try:
            arr = np.asarray(data[key], dtype=float)
        except (TypeError, ValueError):
            problems.append(f"{where}: {key}: not numeric")
            continue
        if arr.ndim != len(shape) or (len(shape) == 2 and arr.shape[1] != shape[1]):
            want = "(T,)" if len(shape) == 1 else f"(T, {shape[1]})"
            problems.append(f"{where}: {key}: wrong shape {arr.shape}, expected {want}")
            continue
        bad = ~np.isfinite(arr)
        if bad.any():
            problems.append(
                f"{where}: {key}: {int(bad.sum())} NaN/inf value(s), first at sample {int(np.argwhere(bad)[0][0])}"
            )
            continue
        arrays[key] = arr
    return arrays


def _check_times(arrays: dict[str, np.ndarray], where: str, problems: list[str]) -> None:
    """t: at least two samples, strictly increasing, at a fixed rate; every series as long as t."""
    t = arrays["t"]
    if len(t) < 2:
        problems.append(f"{where}: t: needs at least 2 samples, got {len(t)}")
    else:
        dt = np.diff(t)
        if np.any(dt <= 0):
            problems.append(f"{where}: t: not strictly increasing (first at sample {int(np.argmax(dt <= 0)) + 1})")
        elif np.abs(dt - dt.mean()).max() > 1e-6 + 1e-3 * dt.mean():
            problems.append(f"{where}: t: not sampled at a fixed rate (steps {dt.min():.5g}..{dt.max():.5g} s)")
    for key, arr in arrays.items():
        if key != "t" and len(arr) != len(t):
            problems.append(f"{where}: {key}: {len(arr)} samples but t has {len(t)}")


def _check_labels(scalars: dict, arrays: dict[str, np.ndarray], grasps, where: str, problems: list[str]) -> None:
    """The grasp labels known, the object size positive, a perturbed trial's onset inside its recording."""
    if "grasp" in scalars and str(scalars["grasp"]) not in grasps:
        problems.append(f"{where}: grasp: unknown grasp label {scalars['grasp']!r}; known: {list(grasps)}")
    if scalars.get("new_grasp") and str(scalars["new_grasp"]) not in grasps:
        problems.append(f"{where}: new_grasp: unknown grasp label {scalars['new_grasp']!r}; known: {list(grasps)}")
    if "object_size" in scalars and not (isinstance(scalars["object_size"], float) and scalars["object_size"] > 0):
        problems.append(f"{where}: object_size: must be a positive number [m], got {scalars['object_size']!r}")
    if scalars.get("perturbed") and "t" in arrays:
        onset = scalars.get("onset_time", math.nan)
        if not (isinstance(onset, float) and arrays["t"][0] < onset < arrays["t"][-1]):
            problems.append(
                f"{where}: onset_time: a perturbed trial needs an onset inside the recording, got {onset!r}"
            )


def _check_trial(name: str, data, grasps, problems: list[str]) -> Trial | None:
    """The trial in ``data`` (an npz's fields), or None with every problem appended to ``problems``."""
    start = len(problems)
    where = f"{name}: trial {Path(name).stem}"
    arrays = _checked_arrays(data, where, problems)
    scalars = {}
    for key in _SCALARS:
        if key not in data:
            problems.append(f"{where}: {key}: missing field")
            continue
        scalars[key] = np.asarray(data[key]).item()
    if "t" in arrays:
        _check_times(arrays, where, problems)
    for key in ("hand_quat", "target_quat"):
        if key in arrays and np.abs(np.linalg.norm(arrays[key], axis=1) - 1.0).max() > 1e-3:
            problems.append(f"{where}: {key}: quaternions are not unit norm")
    _check_labels(scalars, arrays, grasps, where, problems)
    if len(problems) > start:
        return None
    return Trial(
        name=name,
        t=arrays["t"],
        hand_pos=arrays["hand_pos"],
        hand_quat=arrays["hand_quat"] / np.linalg.norm(arrays["hand_quat"], axis=1, keepdims=True),
        fingers=arrays["fingers"],
        target_pos=arrays["target_pos"],
        target_quat=arrays["target_quat"] / np.linalg.norm(arrays["target_quat"], axis=1, keepdims=True),
        grasp=str(scalars["grasp"]),
        object_size=float(scalars["object_size"]),
        perturbed=bool(scalars["perturbed"]),
        onset_time=float(scalars["onset_time"]),
        new_grasp=str(scalars["new_grasp"]),
        synthetic=bool(scalars["synthetic"]),
    )


def load_trial(path, grasps=DEFAULT_GRASPS) -> Trial:
    """Load and validate one trial file; raises :class:`DemonstrationError` listing every problem."""
    problems: list[str] = []
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            trial = _check_trial(path.name, data, grasps, problems)
    except (OSError, ValueError) as exc:
        raise DemonstrationError([f"{path.name}: cannot be read as NPZ: {exc}"]) from None
    if problems or trial is None:
        raise DemonstrationError(problems or [f"{path.name}: no trial"])
    return trial


def load_demonstrations(directory, grasps=DEFAULT_GRASPS) -> list[Trial]:
    """Load every ``*.npz`` trial in ``directory``, sorted by name.

    Every file is checked; when any has problems a single
    :class:`DemonstrationError` lists all of them (file, trial, field).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DemonstrationError([f"{directory}: not a directory"])
    files = sorted(directory.glob("*.npz"))
    if not files:
        raise DemonstrationError([f"{directory}: no *.npz trial files"])
    problems: list[str] = []
    trials = []
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as data:
                trial = _check_trial(f.name, data, grasps, problems)
        except (OSError, ValueError) as exc:
            problems.append(f"{f.name}: cannot be read as NPZ: {exc}")
            continue
        if trial is not None:
            trials.append(trial)
    if problems:
        raise DemonstrationError(problems)
    return trials
