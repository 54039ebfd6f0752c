"""One simulated trial on a rig, as a row of plain values (what the demo and the sweeps run)."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..sim.scenarios import ScenarioRunner
    from .rig import SimRig

#: The seeds every tuning decision was made on; reported figures come from others.
TUNING_SEEDS = range(1000, 30000)
#: Where the reported trials' seeds start (held out from tuning).
DEFAULT_SEED_BASE = 50000

__all__ = ["run_trial", "run_trials", "TrialWorker", "TUNING_SEEDS", "DEFAULT_SEED_BASE"]


def run_trial(rig, runner, task: dict) -> tuple[dict, dict]:
    """Run ``task`` (see :meth:`TrialWorker.run`) on ``rig``; return (row, artifacts).

    The row is the trial's summary (:meth:`~cds_service.sim.scenarios.TrialResult.summary`)
    with the mode; with ``record`` it carries the time series under ``log``. Artifacts are
    bytes and arrays (``snapshot.png``, ``frames``, ``recording.mcap``), made in a temporary
    folder on the worker's node and returned, so that a trial on another node is recorded too.
    """
    from ..sim.scenarios import scenario_params

    params = scenario_params(task["scenario"], runner.scene, **dict(task.get("params") or {}))
    artifacts: dict = {}
    with tempfile.TemporaryDirectory(prefix="cds-trial-") as tmp:
        snap = Path(tmp) / "snapshot.png" if task.get("snapshot") else None
        frames: list | None = [] if task.get("frames") else None
        mcap = Path(tmp) / "recording.mcap" if task.get("recording") else None
        with _recording(rig, mcap):
            res = runner.run(
                task["scenario"],
                seed=int(task["seed"]),
                record=bool(task.get("record")),
                snapshot=snap,
                frames=frames,
                params=params,
            )
        if snap is not None and snap.is_file():
            artifacts["snapshot.png"] = snap.read_bytes()
        if frames:
            artifacts["frames"] = np.stack(frames)
        if mcap is not None and mcap.is_file():
            artifacts["recording.mcap"] = mcap.read_bytes()
    row = res.summary() | {"mode": task["mode"]}
    if task.get("record"):
        row["log"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.log.items()}
    return row, artifacts


@contextlib.contextmanager
def _recording(rig, path: Path | None):
    """The trial recorded as MCAP at ``path`` (needs the ros2 extra; without it, unrecorded)."""
    if path is None:
        yield
        return
    try:
        from ..service.bridges.recording import Recorder
    except ImportError:
        yield
        return
    # On the sim client's own session: it publishes the joint states, targets and grasps, and
    # receives the service's commands and status (peers do not forward for one another).
    with Recorder(rig.client.session, rig.config.service.robot_id, path):
        yield


class TrialWorker:
    """One service and one PyBullet client on a Ray worker, kept across trials.

    Made with the grasp set as data (its ``to_dict()``), so that a worker on another node
    needs no file. A rig (:class:`~cds_service.experiments.rig.SimRig`) is built for a
    mode and the service's overrides, and rebuilt only when one of them changes; each trial
    still starts in a physics world built anew, with fresh IKs and the robot's clock from 0
    (:meth:`~cds_service.sim.scenarios.ScenarioRunner.run`), so a row depends on its task
    alone, not on the trials this worker ran before. Run as a
    Ray actor by :func:`run_trials`; usable as a plain object in one process too.
    """

    def __init__(self, grasp_set: dict):
        from ..cds.grasp_set import GraspSet

        self._grasp_set = GraspSet.from_dict(grasp_set)
        self._key: tuple | None = None
        self._rig: SimRig | None = None
        self._runner: ScenarioRunner | None = None

    def pid(self) -> int:
        """This worker's process id."""
        return os.getpid()

    def _rig_for(self, task: dict) -> tuple[SimRig, ScenarioRunner]:
        from ..sim.scenarios import ScenarioRunner
        from .rig import SimRig

        mode, overrides = task["mode"], dict(task.get("overrides") or {})
        key = _rig_group(task)  # the key run_trials hands trials out by
        if key != self._key or self._rig is None or self._runner is None:
            self.close()
            rig = SimRig(self._grasp_set, mode, overrides=overrides)
            self._rig, self._runner = rig, ScenarioRunner(rig.client, mode)
            self._key = key
        return self._rig, self._runner

    def run(self, task: dict) -> dict:
        """Run one trial; return its row (its error in ``error`` when it raised) and its artifacts.

        ``task``: ``scenario``, ``mode``, ``seed``, ``params`` (the scenario's),
        ``overrides`` (the service's configuration), and optionally ``record`` (keep the
        time series), ``snapshot``, ``frames`` and ``recording`` (return a PNG, animation
        frames, an MCAP recording as ``artifacts``).
        """
        t0 = time.perf_counter()
        row: dict = {"error": None}
        try:
            rig, runner = self._rig_for(task)
            result, artifacts = run_trial(rig, runner, task)
            row |= result
        except Exception as exc:  # a row with its error; the rig is rebuilt for the next trial
            row["error"] = f"{type(exc).__name__}: {exc}"
            artifacts = {}
            self.close()
        row["wall_s"] = time.perf_counter() - t0
        row |= _where()
        return {"row": row, "artifacts": artifacts}

    def close(self) -> None:
        """Close the rig (its service and physics)."""
        if self._rig is not None:
            try:
                self._rig.close()
            finally:
                self._rig, self._runner, self._key = None, None, None


def _where() -> dict:
    """The node and process a trial ran on."""
    node = None
    try:
        import ray

        if ray.is_initialized():
            node = ray.get_runtime_context().get_node_id()
    except Exception:  # pragma: no cover - outside Ray
        node = None
    return {"node_id": node, "hostname": platform.node(), "pid": os.getpid()}


def _lost(exc: BaseException) -> dict:
    """The row of a trial whose worker died more often than it may be restarted."""
    row = {"error": f"worker lost: {type(exc).__name__}: {exc}", "node_id": None, "hostname": None, "pid": None}
    return {"row": row, "artifacts": {}}


def _rig_group(task: dict) -> tuple:
    return task["mode"], json.dumps(task.get("overrides") or {}, sort_keys=True)


def run_trials(
    grasp_set: dict, tasks: list[dict], *, address: str | None = None, cpus_per_trial: float = 1.0
) -> Iterator[tuple[int, dict, dict]]:
    """Run ``tasks`` on :class:`TrialWorker` actors of ``grasp_set`` (a ``GraspSet.to_dict()``).

    Yields ``(task index, row, artifacts)`` as trials finish, through the project's one
    engine (:func:`~cds_service.parallel.run_actors`: Ray, local or a cluster): one actor
    per ``cpus_per_trial`` CPUs, a trial that raises a row with its error, a worker that
    dies restarted and its trial run again.
    """
    from ..parallel import run_actors

    for i, out in run_actors(
        TrialWorker, (grasp_set,), tasks, group=_rig_group, address=address, cpus=cpus_per_trial, lost=_lost
    ):
        yield i, out["row"], out["artifacts"]
