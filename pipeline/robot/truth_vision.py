"""Perfect perception, for diagnosis only (``asap run robot --truth-poses``).

Answers the executor's queries from the world's ground truth, in the base frame the robot
would have with a perfect calibration (the arm's hidden bias compensated), with no latency.
The gap between a run with it and a run with the real vision service is the price of
perception. Never used to act in a real run.
"""

from __future__ import annotations

import math

import numpy as np

from calibration.transforms import make_transform
from pipeline.robot.vision_service import Observation, VisionService
from synthetic import mjcf
from vision.pose import ObjectPose


class TruthVision(VisionService):
    """A ``VisionService`` whose observations are the world's truth (same queries)."""

    def __init__(self, world, **kw) -> None:
        super().__init__(detector=None, segmenter=None, clock=lambda: world.time, **kw)
        self.world = world

    def calibrate_from_truth(self) -> None:
        w = self.world
        R, t = w.T_world_base[:3, :3], w.T_world_base[:3, 3] + w.bias_world
        T_base_world = make_transform(R.T, -R.T @ t)      # commands land where they are meant
        self.T_cam_board = np.linalg.inv(w._state.T_world_cam)   # the world frame is the board frame
        self.T_base_cam = T_base_world @ w._state.T_world_cam

    def process(self, frame) -> Observation:
        w, T = self.world, self.T_base_board
        poses = []
        for p in w.truth():
            R = T[:3, :3] @ p.T_world_peg[:3, :3]
            x = R[:, 0]
            poses.append(ObjectPose(category="peg", valid=True, position=T[:3, :3] @ p.T_world_peg[:3, 3] + T[:3, 3],
                                    rotation=R, yaw=math.atan2(x[1], x[0]), symmetry=3 if p.shape == "tri" else 6,
                                    shape=p.shape, confidence=1.0, track_id=p.index + 1, timestamp=frame.timestamp))
        for k, xy in enumerate(mjcf.pole_positions(w.config)):
            c = np.array([xy[0], xy[1], w.config.board.pole_height / 2])
            poses.append(ObjectPose(category="pole", valid=True, position=T[:3, :3] @ c + T[:3, 3], rotation=T[:3, :3],
                                    confidence=1.0, track_id=100 + k, timestamp=frame.timestamp))
        return Observation(frame_time=frame.timestamp, poses=poses, compute_s=0.0, detections=len(poses),
                           tracks=np.zeros((0, 8)), camera=frame.camera)

    def tracks_covering(self, category: str, p_base: np.ndarray, *, margin_px: float = 4.0) -> set[int]:
        """The truth objects of ``category`` within 5 mm of ``p_base`` (the image check's oracle)."""
        obs = self.last
        if obs is None:
            return set()
        return {int(p.track_id) for p in obs.poses
                if p.category == category and np.linalg.norm(p.position - np.asarray(p_base)) < 0.005}
