"""Skip camera renders whose frames nobody reads (Mesa renders cost ~40 ms a camera on 2 CPU cores).

robosuite renders every enabled camera at every control step. In LIBERO evaluation and RL rollouts a
chunked policy reads the wrist image only where it re-plans, and nothing reads the frames of the
reset and settle steps before the last one. Disabling robosuite's camera observables would change
their sampling timers and zero their values; a gate on ``MjSim.render`` leaves robosuite's bookkeeping
as it is and returns the camera's previous frame instead of rendering a new one.

Example:
    >>> gate = RenderGate.installed_on(sim)  # doctest: +SKIP
    >>> gate.skip = frozenset({"robot0_eye_in_hand"})  # doctest: +SKIP
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

__all__ = ["RenderGate"]


class RenderGate:
    """Wraps a robosuite ``MjSim.render``: cameras in ``skip`` return their last frame, unrendered.

    A camera is rendered the first time it is asked for at a given size, whatever ``skip`` says, so
    a skipped frame is always a real (older) frame of the same camera. ``rendered`` counts the real
    renders per camera and ``skipped`` the reused ones.
    """

    def __init__(self, sim: Any) -> None:
        self._render = sim.render
        self._last: dict[tuple, np.ndarray | tuple] = {}
        self.skip: frozenset[str] = frozenset()
        self.rendered: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        sim.render = self  # an instance attribute shadows the method; robosuite calls self.sim.render

    @classmethod
    def installed_on(cls, sim: Any) -> RenderGate:
        """The gate on ``sim``, installed now if it has none (a hard reset builds a new sim)."""
        gate = sim.__dict__.get("render")
        return gate if isinstance(gate, cls) else cls(sim)

    def render_now(self, *args: Any, **kwargs: Any) -> Any:
        """Render with ``MjSim.render``'s arguments whatever ``skip`` says, outside the counts and the
        reused frames (the evaluation videos' own larger frames)."""
        return self._render(*args, **kwargs)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        camera = kwargs.get("camera_name")
        key = (camera, *args, *sorted((k, v) for k, v in kwargs.items() if k != "camera_name"))
        if camera in self.skip and key in self._last:
            self.skipped[camera] += 1
            return self._last[key]
        out = self._render(*args, **kwargs)
        self._last[key] = out
        self.rendered[camera] += 1
        return out
