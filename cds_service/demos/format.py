"""The demonstration format (docs/demonstrations.md): one NPZ file per trial.

Arrays per trial (T samples at a fixed rate, 50 Hz in the paper):

    t            (T,)     time stamps [s], strictly increasing, fixed step
    hand_pos     (T, 3)   hand (palm) position in the world frame [m]
    hand_quat    (T, 4)   hand orientation, unit quaternion (x, y, z, w)
    fingers      (T, M)   the hand's M finger motors [rad or m], in the robot profile's order
                          (the iCub: 9 motors, axes 7..15)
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
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..kinematics.profile import HandMap, load_profile

__all__ = [
    "DEFAULT_GRASPS",
    "DEFAULT_PERTURBED",
    "DEFAULT_UNPERTURBED",
    "default_hand",
    "DemonstrationError",
    "Trial",
    "save_trial",
    "load_trial",
    "load_demonstrations",
    "scan_demonstrations",
    "LIMITS",
    "Limits",
]

#: The default grasp set.
DEFAULT_GRASPS = ("power_palm_down", "power_palm_up", "pinch")

#: Unperturbed trials per grasp that the demo learns from.
DEFAULT_UNPERTURBED = 12
#: Perturbed trials per grasp that the demo learns from: enough for the gains' relation to be
#: decided the same way on every seed tried (docs/alpha-beta.md). With 12 a grasp, the slope of
#: c against the hand's speed was -0.9 (p 0.57) on the demo's seed, with 24 -3.4 (p 0.09), with
#: 48 -4.7 (p 0.0002), and -5.3 and -3.1 (p < 0.02) on seeds 1 and 2 (``cds bench kernels --perturbed``).
DEFAULT_PERTURBED = 48

_ARRAYS = {
    "t": (1,),
    "hand_pos": (2, 3),
    "hand_quat": (2, 4),
    "fingers": (2, 0),  # (T, the hand's motors)
    "target_pos": (2, 3),
    "target_quat": (2, 4),
}
_SCALARS = ("grasp", "object_size", "perturbed", "onset_time", "new_grasp", "synthetic")


@dataclass(frozen=True)
class Limits:
    """What a trial of a hand may hold (docs/demonstrations.md, "Limits"); beyond them it is refused."""

    position_m: float = 2.0  # |coordinate| of the hand and the target: no arm reaches 2 m from the origin
    finger_margin_rad: float = 0.5  # a finger angle at most this far outside its motor's range
    duration_s: float = 600.0  # a reach lasts seconds, not more than ten minutes
    step_s: tuple[float, float] = (1e-4, 1.0)  # sampled at 1 Hz to 10 kHz
    object_size_m: float = 0.5  # an object a hand can grasp
    moves_m: float = 0.005  # the hand travels at least 5 mm, or a finger turns at least moves_rad
    moves_rad: float = 0.01
    end_at_target_m: float = 0.10  # the hand ends within 10 cm of the target's last position


#: The limits the loader applies.
LIMITS = Limits()


def default_hand() -> HandMap:
    """The hand demonstrations are checked against when none is given: the default profile's first arm's."""
    return load_profile().arm().hand


#: Array dtypes a trial's series may have: integers or floats (no complex, bool, text or objects).
_REAL_KINDS = "iuf"
#: What reading a damaged archive raises (truncated, not a zip, a damaged member).
_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError)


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


def _checked_arrays(data, where: str, problems: list[str], hand: HandMap) -> dict[str, np.ndarray]:
    """The time series present, numeric, of the right shape and finite; a problem for each other one."""
    arrays = {}
    for key, shape in _ARRAYS.items():
        if key == "fingers":
            shape = (2, hand.n_motors)
        if key not in data:
            problems.append(f"{where}: {key}: missing field")
            continue
        raw = np.asarray(data[key])
        if raw.dtype.kind not in _REAL_KINDS:
            what = "complex" if raw.dtype.kind == "c" else "not real numbers"
            problems.append(f"{where}: {key}: dtype {raw.dtype} ({what}); expected integers or floats")
            continue
        arr = raw.astype(float)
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
        if _out_of_reach(key, arr, where, problems, hand):
            continue
        arrays[key] = arr
    return arrays


def _out_of_reach(key: str, arr: np.ndarray, where: str, problems: list[str], hand: HandMap) -> bool:
    """True (with the problem appended) when a series holds magnitudes no hand reaches (``LIMITS``)."""
    if key in ("hand_pos", "target_pos") and arr.size and np.abs(arr).max() > LIMITS.position_m:
        i = int(np.argwhere(np.abs(arr) > LIMITS.position_m)[0][0])
        problems.append(
            f"{where}: {key}: {np.abs(arr).max():.3g} m at sample {i}, beyond the {LIMITS.position_m:g} m a hand"
            " reaches (positions are in metres)"
        )
        return True
    if key == "fingers" and arr.size:
        ranges = hand.ranges
        lo, hi = ranges[:, 0] - LIMITS.finger_margin_rad, ranges[:, 1] + LIMITS.finger_margin_rad
        outside = (arr < lo) | (arr > hi)
        if outside.any():
            i, j = (int(v) for v in np.argwhere(outside)[0])
            problems.append(
                f"{where}: fingers: motor {hand.motors[j]} at {arr[i, j]:.3g} (sample {i}), outside its range"
                f" {ranges[j, 0]:g}..{ranges[j, 1]:.3g} (angles are in radians, lengths in metres)"
            )
            return True
    return False


def _check_motion(arrays: dict[str, np.ndarray], where: str, problems: list[str]) -> None:
    """The hand moves, and ends at its target (a constant or a reversed trial is not a reach)."""
    if not {"hand_pos", "fingers", "target_pos"} <= set(arrays) or len(arrays["hand_pos"]) < 2:
        return
    hand, fingers, target = arrays["hand_pos"], arrays["fingers"], arrays["target_pos"]
    travel = float(np.linalg.norm(np.diff(hand, axis=0), axis=1).sum())
    turn = float(np.ptp(fingers, axis=0).max())
    if travel < LIMITS.moves_m and turn < LIMITS.moves_rad:
        problems.append(
            f"{where}: nothing moves (the hand travels {1000 * travel:.2g} mm, the fingers turn {turn:.2g} rad):"
            " not a reach"
        )
        return
    miss = float(np.linalg.norm(hand[-1] - target[-1]))
    if miss > LIMITS.end_at_target_m:
        problems.append(
            f"{where}: the hand ends {100 * miss:.1f} cm from the target's last position (at most"
            f" {100 * LIMITS.end_at_target_m:g} cm): not a reach to it (reversed, or another frame?)"
        )


def _scalar(data, key: str, where: str, problems: list[str]):
    """A 0-d field's value, or None with a problem (an array where one value belongs)."""
    value = np.asarray(data[key])
    if value.size != 1:
        problems.append(f"{where}: {key}: one value expected, got an array of shape {value.shape}")
        return None
    if value.dtype.kind in "cO":
        problems.append(f"{where}: {key}: dtype {value.dtype} is not a label, number or flag")
        return None
    return value.reshape(()).item()


def _check_times(arrays: dict[str, np.ndarray], where: str, problems: list[str]) -> None:
    """t: at least two samples, strictly increasing, at a fixed rate; every series as long as t."""
    t = arrays["t"]
    if len(t) < 2:
        problems.append(f"{where}: t: needs at least 2 samples, got {len(t)}")
    else:
        dt = np.diff(t)
        lo, hi = LIMITS.step_s
        if np.any(dt <= 0):
            problems.append(f"{where}: t: not strictly increasing (first at sample {int(np.argmax(dt <= 0)) + 1})")
        elif np.abs(dt - dt.mean()).max() > 1e-6 + 1e-3 * dt.mean():
            problems.append(f"{where}: t: not sampled at a fixed rate (steps {dt.min():.5g}..{dt.max():.5g} s)")
        elif not lo <= dt.mean() <= hi or t[-1] - t[0] > LIMITS.duration_s:
            problems.append(
                f"{where}: t: {len(t)} samples over {t[-1] - t[0]:.3g} s, steps of {dt.mean():.3g} s: a trial lasts"
                f" at most {LIMITS.duration_s:g} s, sampled every {lo:g} to {hi:g} s (times are in seconds)"
            )
    for key, arr in arrays.items():
        if key != "t" and len(arr) != len(t):
            problems.append(f"{where}: {key}: {len(arr)} samples but t has {len(t)}")


def _check_labels(scalars: dict, arrays: dict[str, np.ndarray], grasps, where: str, problems: list[str]) -> None:
    """The grasp labels known, the object size positive, a perturbed trial's onset inside its recording."""
    if "grasp" in scalars and str(scalars["grasp"]) not in grasps:
        problems.append(f"{where}: grasp: unknown grasp label {scalars['grasp']!r}; known: {list(grasps)}")
    if scalars.get("new_grasp") and str(scalars["new_grasp"]) not in grasps:
        problems.append(f"{where}: new_grasp: unknown grasp label {scalars['new_grasp']!r}; known: {list(grasps)}")
    size = scalars.get("object_size")
    if "object_size" in scalars and not (isinstance(size, float) and 0 < size <= LIMITS.object_size_m):
        problems.append(
            f"{where}: object_size: must be a positive number [m] up to {LIMITS.object_size_m:g}, got {size!r}"
        )
    if scalars.get("perturbed") and "t" in arrays:
        onset = scalars.get("onset_time", math.nan)
        if not (isinstance(onset, float) and arrays["t"][0] < onset < arrays["t"][-1]):
            problems.append(
                f"{where}: onset_time: a perturbed trial needs an onset inside the recording, got {onset!r}"
            )


def _check_trial(name: str, data, grasps, problems: list[str], hand: HandMap) -> Trial | None:
    """The trial in ``data`` (an npz's fields), or None with every problem appended to ``problems``."""
    start = len(problems)
    where = f"{name}: trial {Path(name).stem}"
    arrays = _checked_arrays(data, where, problems, hand)
    scalars = {}
    for key in _SCALARS:
        if key not in data:
            problems.append(f"{where}: {key}: missing field")
            continue
        value = _scalar(data, key, where, problems)
        if value is not None:
            scalars[key] = value
    if "t" in arrays:
        _check_times(arrays, where, problems)
    _check_motion(arrays, where, problems)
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


def _read(path: Path, grasps, problems: list[str], hand: HandMap) -> Trial | None:
    """One file's trial, or None with its problems appended (a damaged archive is one problem)."""
    start = len(problems)
    try:
        with path.open("rb") as f:  # ours to close, whatever np.load makes of the bytes
            data = np.load(f, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                problems.append(
                    f"{path.name}: one array ({type(data).__name__}), not an .npz archive of a trial's fields"
                )
                return None
            with data:
                return _check_trial(path.name, data, grasps, problems, hand)
    except _READ_ERRORS as exc:
        del problems[start:]  # what was read of a damaged archive says nothing more
        problems.append(
            f"{path.name}: cannot be read as an NPZ trial (truncated, damaged or not an .npz):"
            f" {type(exc).__name__}: {str(exc)[:120]}"
        )
        return None


def load_trial(path, grasps=DEFAULT_GRASPS, hand: HandMap | None = None) -> Trial:
    """Load and validate one trial file (for ``hand``, default :func:`default_hand`); :class:`DemonstrationError` lists every problem."""
    problems: list[str] = []
    path = Path(path)
    trial = _read(path, grasps, problems, default_hand() if hand is None else hand)
    if problems or trial is None:
        raise DemonstrationError(problems or [f"{path.name}: no trial"])
    return trial


def scan_demonstrations(
    directory, grasps=DEFAULT_GRASPS, hand: HandMap | None = None
) -> tuple[list[Trial], dict[str, list[str]]]:
    """Every ``*.npz`` trial in ``directory`` that passes, sorted by name, and each other file's problems.

    The finger motors are checked against ``hand`` (default :func:`default_hand`).

    Raises :class:`DemonstrationError` only when the folder itself is wrong (missing,
    or no ``*.npz`` in it).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise DemonstrationError([f"{directory}: not a directory"])
    files = sorted(directory.glob("*.npz"))
    if not files:
        raise DemonstrationError([f"{directory}: no *.npz trial files"])
    trials, bad = [], {}
    hand = default_hand() if hand is None else hand
    for f in files:
        problems: list[str] = []
        trial = _read(f, grasps, problems, hand)
        if problems or trial is None:
            bad[f.name] = problems or [f"{f.name}: no trial"]
        else:
            trials.append(trial)
    return trials, bad


def load_demonstrations(directory, grasps=DEFAULT_GRASPS, hand: HandMap | None = None) -> list[Trial]:
    """Load every ``*.npz`` trial in ``directory``, sorted by name.

    Every file is checked; when any has problems a single
    :class:`DemonstrationError` lists all of them (file, trial, field), and nothing is
    learned. :func:`scan_demonstrations` returns the good ones and the problems instead.
    """
    trials, bad = scan_demonstrations(directory, grasps, hand)
    if bad:
        raise DemonstrationError([p for problems in bad.values() for p in problems])
    return trials
