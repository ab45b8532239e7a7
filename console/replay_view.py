"""The 3D view of a replay (viser, bound to 127.0.0.1 by default), following the playhead.

Both tools in the left camera frame (through the recorded registration), the plan's
insertion and extraction points, the needle estimate and the left image of the moment; its
time slider seeks the same playhead as the dashboard. Nothing in it commands anything.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from console.playback import Playhead
from console.replay import Recording
from core.geometry import R_to_wxyz


class ReplayView:
    """Scene nodes created once, updated through their handles by :meth:`show`."""

    def __init__(self, rec: Recording, playhead: Playhead, host: str, port: int) -> None:
        import viser

        self.rec, self.playhead = rec, playhead
        self.server = viser.ViserServer(host=host, port=port, label="stitch replay", verbose=False)
        self.port = self.server.get_port()
        gui, scene = self.server.gui, self.server.scene
        self._scene = scene
        gui.add_markdown("**REPLAY** · read-only: a recording plays back, there is no robot")
        self.slider = gui.add_slider("time (s)", 0.0, max(playhead.duration_s, 0.1), 0.05, 0.0)
        self._set = 0.0  # the value this view last gave the slider (not a seek)
        self.image = gui.add_image(np.zeros((48, 64, 3), np.uint8), label="left camera")
        self.events = gui.add_markdown("")
        scene.add_frame("/camera_left", axes_length=0.02, axes_radius=0.001)
        self.tools = {a: scene.add_frame(f"/camera_left/{a}", axes_length=0.01, axes_radius=0.0007, visible=False)
                      for a in ("g1", "g2")}
        self._drawn: dict[str, Any] = {}
        self._image_i = -2

        @self.slider.on_update
        def _(_event: Any) -> None:
            if abs(float(self.slider.value) - self._set) > 1e-6:  # a person moved it: seek
                self.playhead.set(t_s=float(self.slider.value))

    def show(self, t_rel: float) -> None:
        rec, scene = self.rec, self._scene
        t = rec.t0_s + t_rel
        self._set = round(t_rel / 0.05) * 0.05
        self.slider.value = self._set
        for arm, frame in self.tools.items():
            T = rec.arm_pose(arm, t)
            if T is not None and arm in rec.registration:
                T_left = rec.registration[arm] @ T
                frame.position, frame.wxyz, frame.visible = T_left[:3, 3], R_to_wxyz(T_left[:3, :3]), True
        plan = rec.latest(rec.plans, t)
        if plan is not None and self._drawn.get("plan") is not plan:
            self._drawn["plan"] = plan
            for ns, colour in (("plan/insertion", (40, 120, 255)), ("plan/extraction", (255, 140, 0))):
                if ns in plan:
                    scene.add_point_cloud(f"/camera_left/{ns}", plan[ns], colour, point_size=0.002,
                                          precision="float32")
        needle = rec.latest(rec.needles, t)
        if needle is not None and self._drawn.get("needle") is not needle:
            self._drawn["needle"] = needle
            segs = np.stack([needle.arc[:-1], needle.arc[1:]], axis=1)
            scene.add_line_segments("/camera_left/needle", segs, (220, 220, 230), thickness=0.0008)
        i = rec.image_index(t)
        if i != self._image_i:
            self._image_i = i
            pair = rec.image_pair_at(i) if i >= 0 else None
            if pair is not None:
                self.image.image = pair[0][::2, ::2]
        past = [e for e in rec.events if e.get("t", rec.t0_s) <= t][-8:]
        self.events.content = "\n".join(f"- {e.get('t', t) - rec.t0_s:.1f} s **{e.get('kind')}**" for e in past)

    async def run(self, hz: float) -> None:
        """Follow the playhead (a loop of the replay's lifespan)."""
        while True:
            await asyncio.to_thread(self.show, self.playhead.position())
            await asyncio.sleep(1.0 / hz)

    def stop(self) -> None:
        self.server.stop()
