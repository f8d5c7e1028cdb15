"""The robot side's world and its eyes, made the one way every command and benchmark makes them.

``asap run robot``, the loop sweep's workers and the probes/benchmarks that drive a real trial
all need the same pair: a ``PegWorld`` and the vision service that watches it on the world's
clock, with the shipped detector and segmenter (or, for diagnosis only, the world's truth).
Imports are lazy so that callers that never build a world stay light.
"""

from __future__ import annotations

PERCEPTIONS = ("vision", "truth")


def world_and_vision(perception: str = "vision", *, config=None):
    """(world, vision): a fresh ``PegWorld`` and what sees it.

    ``perception`` "vision": ``VisionService`` with the shipped detector and segmenter
    (``vision/weights``), whose clock is the world's time in seconds; "truth": ``TruthVision``,
    the world's ground truth behind the same queries (``--truth-poses``, diagnosis only).
    ``config``: a ``VisionConfig`` (default: its defaults). Raises ``WeightsError`` when the
    shipped weights are missing and ``GLBackendError`` when no headless GL context can be made.
    """
    if perception not in PERCEPTIONS:
        raise ValueError(f"perception must be one of {PERCEPTIONS}, got {perception!r}")
    from synthetic.peg_world import PegWorld

    world = PegWorld()
    kw = {} if config is None else {"config": config}
    try:
        if perception == "truth":
            from pipeline.robot.truth_vision import TruthVision

            return world, TruthVision(world, **kw)
        from pipeline.robot.vision_service import VisionService
        from vision.detector import Detector
        from vision.segmenter import Segmenter

        # No pole box refiner on the robot (fifty-third session): the robot reads its poles from
        # their masks and depth through the layout fit, not from box IoU; paired on worlds
        # 40580-40589 at 0 s, the refiner changed 2 of 10 trials and failed one (40583: a
        # triangle's grasp 30 deg off in yaw) that succeeds without it, at ~15 ms a frame (12 poles)
        return world, VisionService(detector=Detector(refiner="off"), segmenter=Segmenter.load_default(),
                                    clock=lambda: world.time, **kw)
    except BaseException:
        world.close()          # no world left holding a GL context when its eyes could not be made
        raise
