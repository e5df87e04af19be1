"""Success detectors of the ``mjwarp`` simulator, vectorised over worlds.

Each is robosuite 1.5.2's ``_check_success`` of the task, term by term, on the rows
:class:`~hevo.plugins.simulators._mjwarp_batch.Layout` describes (body positions, the grip site,
and the contact summary in place of robosuite's loop over ``sim.data.contact``):

* ``lift`` (``Lift``): the cube's body is more than 4 cm above the table top.
* ``stack`` (``Stack.staged_rewards``, ``r_stack > 0``): cubeA is lifted 4 cm above the table, a
  contact joins cubeA's and cubeB's contact geoms, and cubeA is not grasped (robosuite's
  ``_check_grasp``: a contact of cubeA's geoms with each finger pad).
* ``square`` (``NutAssembly`` with ``single_object_mode=2``): some nut is on its peg (within 3 cm
  of the peg's axis in x and y, below 5 cm over the table) while the grip site is more than
  ``atanh(0.4) / 10`` m from it (robosuite's ``r_reach < 0.6``).

Only the control plane calls these (through ``Scene.success``); harness code never sees them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._mjwarp_batch import LEFT_PAD, RIGHT_PAD, Layout


def _touch(rows: np.ndarray, lay: Layout, a: int, b: int) -> np.ndarray:
    t = rows[:, lay.touch]
    out: np.ndarray = np.asarray(t[:, a * lay.nclass + b] > 0.5)
    return out


def grasping(rows: np.ndarray, lay: Layout, obj_class: int) -> np.ndarray:
    """robosuite's ``_check_grasp``: both finger pads touch the object's contact geoms."""
    both: np.ndarray = _touch(rows, lay, LEFT_PAD, obj_class) & _touch(rows, lay, RIGHT_PAD,
                                                                      obj_class)
    return both


def success(task: str, meta: dict[str, Any], lay: Layout, classes: dict[str, tuple[int, int]],
            rows: np.ndarray) -> np.ndarray:
    """Per world (row), does the task's detector say success?"""
    rows = np.atleast_2d(rows)
    table = float(meta["table_offset"][2])
    det = meta["detector"]
    if task == "lift":
        z = rows[:, lay.body(det["cube"])][:, 2]
        return np.asarray(z > table + 0.04)
    if task == "stack":
        a = rows[:, lay.body(det["cubeA"])]
        lifted = a[:, 2] > table + 0.04
        ca, cb = classes["cubeA"][0], classes["cubeB"][0]
        touching = _touch(rows, lay, ca, cb)
        return np.asarray(~grasping(rows, lay, ca) & lifted & touching)
    if task == "square":
        eef = rows[:, lay.eef_pos]
        out = np.zeros(len(rows), dtype=bool)
        for nut, peg in zip(det["nuts"], det["pegs"], strict=True):
            p = rows[:, lay.body(nut)][:, :3]
            q = rows[:, lay.body(peg)][:, :3]
            dist = np.linalg.norm(eef - p, axis=1)
            r_reach = 1 - np.tanh(10.0 * dist)
            on = ((np.abs(p[:, 0] - q[:, 0]) < 0.03) & (np.abs(p[:, 1] - q[:, 1]) < 0.03)
                  & (p[:, 2] < table + 0.05))
            out |= on & (r_reach < 0.6)
        return out
    raise ValueError(f"no mjwarp detector for task {task!r}")
