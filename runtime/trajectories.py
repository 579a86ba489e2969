"""A crowd's trajectories, frame by frame, as a CSV table for analysis.

Pedestrian-dynamics work measures a simulated crowd as it measures a filmed one: from
the trajectories (speed against density, flow through a gap, who walked with whom).
:class:`TrajectoryRecorder` keeps, at each frame of a :class:`runtime.scene.CrowdScene`,
every character's ground position, height, heading, speed, group, waypoint and avatar,
as arrays appended in memory (no per-character Python), and :meth:`~TrajectoryRecorder.write`
writes them as one CSV table, atomically (a temporary file renamed into place):

    frame,time_s,id,x_m,y_m,z_m,heading_deg,speed_mps,group,waypoint,avatar

``y_m`` is the ground's height under the character; ``heading_deg`` is about +Y from
+Z (towards +X); ``group`` and ``waypoint`` are -1 where there is none; ``avatar`` is the
index of the character's avatar in the population (``CrowdScene.kind_of``). A scene's
moving obstacles (:mod:`runtime.movers`: carts, vehicles) follow the characters in each
frame, with ids after theirs (N, N + 1, ...) and ``avatar`` -1.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

COLUMNS = ("frame", "time_s", "id", "x_m", "y_m", "z_m", "heading_deg", "speed_mps", "group", "waypoint",
           "avatar")


class TrajectoryError(ValueError):
    """A trajectory file cannot be written where asked."""


class TrajectoryRecorder:
    """Per-frame rows of a crowd scene (see the module doc)."""

    def __init__(self, path):
        self.path = Path(path)
        if self.path.suffix.lower() != ".csv":
            raise TrajectoryError(f"{self.path}: trajectories are written as a .csv table")
        if not self.path.parent.is_dir():
            raise TrajectoryError(f"{self.path}: the folder {self.path.parent} does not exist")
        self._rows: list[np.ndarray] = []
        self.frames = 0

    def record(self, world, time_s: float, dt: float) -> None:
        """Append one frame of ``world`` (a :class:`runtime.scene.CrowdScene`) just
        updated by ``dt`` seconds (the speed is that step's displacement over it)."""
        crowd, loco = world.crowd, world.loco
        n = world.count
        origin = world.origin if getattr(world, "origin", None) is not None else \
            np.stack([crowd.position[:, 0], np.zeros(n), crowd.position[:, 1]], 1)
        waypoint = crowd.waypoint if crowd.waypoint is not None else np.full(n, -1)
        rows = np.empty((n, len(COLUMNS)))
        rows[:, 0] = self.frames
        rows[:, 1] = time_s
        rows[:, 2] = np.arange(n)
        rows[:, 3:6] = origin
        rows[:, 6] = np.degrees(loco.heading)
        step = loco.last_displacement
        rows[:, 7] = np.hypot(step[:, 0], step[:, 1]) / dt if dt > 0 else 0.0
        rows[:, 8] = crowd.group
        rows[:, 9] = waypoint
        rows[:, 10] = world.kind_of
        self._rows.append(rows)
        movers = getattr(world, "movers", None)
        if movers is not None:
            st = movers.at(time_s)
            m = movers.count
            rows = np.full((m, len(COLUMNS)), -1.0)
            rows[:, 0] = self.frames
            rows[:, 1] = time_s
            rows[:, 2] = n + np.arange(m)
            rows[:, 3], rows[:, 5] = st.position[:, 0], st.position[:, 1]
            rows[:, 4] = world.ground_height(st.position[:, 0], st.position[:, 1])
            rows[:, 6] = np.degrees(st.heading)
            rows[:, 7] = np.hypot(st.velocity[:, 0], st.velocity[:, 1])
            self._rows.append(rows)
        self.frames += 1

    def write(self) -> Path:
        """Write the table; returns its path."""
        table = np.concatenate(self._rows) if self._rows else np.zeros((0, len(COLUMNS)))
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        fmt = ["%d", "%.4f", "%d", "%.4f", "%.4f", "%.4f", "%.2f", "%.4f", "%d", "%d", "%d"]
        try:
            np.savetxt(tmp, table, fmt=fmt, delimiter=",", header=",".join(COLUMNS), comments="")
            os.replace(tmp, self.path)
        finally:
            if tmp.exists():
                tmp.unlink()
        return self.path
