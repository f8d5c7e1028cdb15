"""``asap run loop --record DIR``: what a trial looked like, for people and for the recogniser.

Writes, each file complete or absent (temporary names until the trial ends):

- ``remote.mp4``: the remote camera as the robot processed it (ASAP: with its tracks drawn)
  or as the teleoperator's video showed it;
- ``display.mp4`` and ``display/NNNNN.png`` (ASAP): the operator's view, the paper's
  alpha-blended display: the replica rendered without blood, with the objects and tools of
  the latest feedback overlaid semi-transparent in yellow where the robot sees them;
- ``kinematics.csv``: the operator's master at 50 Hz: time, per arm pivot x y z (m, base
  frame), shaft azimuth (rad), jaw (rad), and the surgeme label being performed (0: none);
- ``segments.jsonl``: every surgeme the operator performed (label, arm, start, end, intended object);
- ``surgemes.jsonl`` (ASAP): every surgeme sent, its truth, and what the robot did with it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from common.files import atomic_write_text
from common.video import Mp4Writer
from pipeline.robot.run import VideoRecorder

YELLOW = (40, 220, 255)        # BGR
RADIUS_M = {"peg": 0.011, "pole": 0.003, "tool": 0.004}


class Recording:
    def __init__(self, folder: Path, *, mode: str, display_hz: float = 5.0) -> None:
        self.dir, self.mode, self.display_hz = Path(folder), mode, display_hz
        self.dir.mkdir(parents=True, exist_ok=True)
        self.remote = VideoRecorder(self.dir / "remote.mp4", 5.0 if mode == "asap" else 10.0, label="remote t")
        self.display_video = Mp4Writer(self.dir / "display.mp4", display_hz)
        self._n_display = 0

    def on_remote_frame(self, frame, obs) -> None:
        """A remote camera frame (with the robot's tracks when ``obs`` is given) to ``remote.mp4``."""
        self.remote(frame, obs)

    def display(self, now: float, station) -> None:
        """The operator's alpha-blended view now: replica without blood + the feedback in yellow."""
        import cv2

        w = station.replica.world
        rgb = w.renderer.render(amodal=False, liquid=False).rgb
        base = np.ascontiguousarray(rgb[:, :, ::-1])
        overlay = base.copy()
        fb = station.feedback
        if fb is not None:
            cam = w.scene.camera_model(w._state.fovy_deg)
            T_cam_world = np.linalg.inv(w._state.T_world_cam)
            items = [(o.category, np.array(o.position)) for o in fb.objects]
            items += [("tool", np.array(t.tip)) for t in fb.tools]
            for cat, p_base in items:
                pc = T_cam_world[:3, :3] @ w.base_to_world(p_base) + T_cam_world[:3, 3]
                if pc[2] <= 0.01:
                    continue
                uv = cam.project(pc[None])[0]
                r = max(2, int(round(cam.fx * RADIUS_M.get(cat, 0.004) / pc[2])))
                cv2.circle(overlay, (int(round(uv[0])), int(round(uv[1]))), r, YELLOW, -1)
        img = cv2.addWeighted(overlay, 0.45, base, 0.55, 0.0)
        cv2.putText(img, f"operator t={now:6.2f}s  {station.state}", (8, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 255), 1)
        (self.dir / "display").mkdir(exist_ok=True)
        tmp = self.dir / "display" / f".{self._n_display:05d}.partial.png"
        cv2.imwrite(str(tmp), img)
        tmp.replace(self.dir / "display" / f"{self._n_display:05d}.png")
        self._n_display += 1
        self.display_video.write(img)

    def finish(self, result: dict, artefacts: dict) -> None:
        self.remote.close()
        self.display_video.close()
        human = artefacts.get("human") or (artefacts["station"].human if artefacts.get("station") else None)
        if human is not None:
            head = "t,x0,y0,z0,azimuth0,jaw0,x1,y1,z1,azimuth1,jaw1,label"
            rows = [",".join(f"{v:.6f}" if isinstance(v, float) else str(v) for v in k) for k in human.kinematics]
            atomic_write_text(self.dir / "kinematics.csv", head + "\n" + "\n".join(rows) + "\n")
            segs = [{"index": s.index, "label": s.label.short, "arm": s.arm, "start": s.start, "end": s.end,
                     "expected_s": s.expected_s, "intended": list(s.intended), "transfer": s.transfer}
                    for s in human.segments]
            atomic_write_text(self.dir / "segments.jsonl", "".join(json.dumps(s) + "\n" for s in segs))
        station = artefacts.get("station")
        if station is not None:
            sent = []
            for s in station.sender.sent:
                d = asdict(s)
                d["label"], d["true_label"] = s.label.short, None if s.true_label is None else s.true_label.short
                sent.append({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()})
            atomic_write_text(self.dir / "surgemes.jsonl", "".join(json.dumps(s, default=str) + "\n" for s in sent))
