"""What happened to the objects in a real-time run: the events a user watches for.

:class:`ObjectWatch` looks at one :class:`~cds_service.sim.world.SimWorld` after each
physics step and says, once each, what an object went through (``cds/<id>/sim/events``,
docs/protocol.md):

- ``placed``: the object was put on its stand (where, and where its rest is);
- ``contact``: the robot touched it (after 0.1 s without touching), with the robot's links;
- ``lifted``: it is off the table and its stands, held up by the robot, at least 1 cm
  above its rest, for 0.1 s;
- ``dropped``: a lifted object has been out of the robot's contact for 0.1 s;
- ``fell``: it came 2 cm below its rest, out of the robot's contact, without having been
  lifted (knocked off its stand).

Every event is one JSON record, ``{"v": 1, "time": t, "event": ..., "object": name,
"position": [x, y, z]}`` with the event's own fields; ``time`` is the sim's clock [s].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["ObjectWatch", "EVENTS", "SETTLE_S", "LIFT_M", "FELL_M"]

#: The event kinds, in the order an object usually goes through them.
EVENTS = ("placed", "contact", "lifted", "dropped", "fell")
#: How long a change must last before it is said [s] (a contact flickers from step to step).
SETTLE_S = 0.1
#: How far above its rest a held object must be to be lifted [m].
LIFT_M = 0.01
#: How far below its rest an object must be to have fallen [m].
FELL_M = 0.02


@dataclass
class _Watched:
    rest: np.ndarray
    apart_since: float | None = None
    up_since: float | None = None
    touched: bool = False
    lifted: bool = False
    fell: bool = False
    links: list[str] = field(default_factory=list)


class ObjectWatch:
    """The events of the objects placed in ``world`` (see the module docstring)."""

    def __init__(self, world):
        self.world = world
        self._watched: dict[str, _Watched] = {}

    @property
    def placed(self) -> list[str]:
        """The objects watched, in the order they were placed."""
        return list(self._watched)

    def place(self, name: str, position, t: float) -> dict:
        """Put ``name`` on its stand(s) at ``position`` [m] and watch it; its ``placed`` event."""
        w = self.world
        centre = np.asarray(position, dtype=float).reshape(3)
        w.set_stands(name, centre)
        w.place(name, centre)
        self._watched[name] = _Watched(rest=centre.copy())
        return self._event(t, "placed", name, rest=centre.tolist())

    def poses(self) -> dict[str, list[float]]:
        """The watched objects' positions [m] (world frame)."""
        return {name: self.world.object_position(name).tolist() for name in self._watched}

    def update(self, t: float) -> list[dict]:
        """The events at sim time ``t`` [s], after a physics step (most ticks: none)."""
        return [e for name, o in self._watched.items() for e in self._update(name, o, t)]

    def _update(self, name: str, o: _Watched, t: float) -> list[dict]:
        w = self.world
        body = w.objects[name]
        touching = w.contacts(body, w.robot)
        supported = w.in_contact(body, w.table) or any(w.in_contact(body, s) for s in w.stands)
        z = float(w.object_position(name)[2])
        out = []
        if touching:
            o.apart_since, o.links = None, sorted(touching)
            if not o.touched:
                o.touched = True
                out.append(self._event(t, "contact", name, links=o.links))
        else:
            o.apart_since = t if o.apart_since is None else o.apart_since
            if o.touched and t - o.apart_since >= SETTLE_S - 1e-9:
                o.touched = False  # a touch after this long apart is a new contact
        held_up = bool(touching) and not supported and z >= o.rest[2] + LIFT_M
        o.up_since = (o.up_since if o.up_since is not None else t) if held_up else None
        if held_up and not o.lifted and o.up_since is not None and t - o.up_since >= SETTLE_S - 1e-9:
            o.lifted = True
            out.append(self._event(t, "lifted", name, height_m=z - float(o.rest[2]), links=o.links))
        apart = o.apart_since is not None and t - o.apart_since >= SETTLE_S - 1e-9
        if o.lifted and apart:
            o.lifted, o.fell = False, True  # down it goes: fallen, said once as dropped
            out.append(self._event(t, "dropped", name))
        if not o.lifted and not o.fell and not touching and z < o.rest[2] - FELL_M:
            o.fell = True
            out.append(self._event(t, "fell", name))
        return out

    def _event(self, t: float, kind: str, name: str, **fields) -> dict:
        position = self.world.object_position(name).tolist()
        return {"v": 1, "time": t, "event": kind, "object": name, "position": position, **fields}
