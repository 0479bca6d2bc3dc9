"""The mapping core driven by a sensor stream (:class:`SensorState`): the state that
the log reader (:mod:`opere_rl.io.trajectories`) and the simulator both feed."""

from __future__ import annotations

import numpy as np

from opere_rl import keys
from opere_rl.messages import CameraFrame, Decision, Detections, LaserScan, PointCloud, Pose2D, SensorMessage
from opere_rl.io.images import square_image
from opere_rl.io.trajectory_options import TrajectoryOptions
from opere_rl.mapping.frontiers import ViewpointFilter
from opere_rl.mapping.pointcloud import pointcloud_to_scan
from opere_rl.mapping.state import ExplorationMapper


class SensorState:
    """The mapping core driven by a sensor stream: the map, the latest pose and
    camera frame, and when each stream last spoke.

    The log reader (:class:`~opere_rl.io.trajectories.TrajectoryBuilder`) and the simulator both feed
    their messages through this, so a state means the same thing from either.
    """

    def __init__(self, options: TrajectoryOptions = TrajectoryOptions()):
        self.options = options
        self.mapper = ExplorationMapper(options.mapping)
        self.pose: Pose2D | None = None
        self.frame: CameraFrame | None = None
        self.last: dict[str, float] = {}  # stream ("scan", "pose", "camera") -> stamp of its last message
        self.scans_without_pose = 0

    def feed(self, message: SensorMessage) -> None:
        """Fold one message in: poses and frames are remembered, scans (and clouds,
        reduced to scans) update the map at the latest pose composed with the
        sensor's mount, detections count objects."""
        if isinstance(message, Pose2D):
            self.pose = message
            self.last["pose"] = message.stamp
        elif isinstance(message, (LaserScan, PointCloud)):
            self.last["scan"] = message.stamp
            scan = message
            if isinstance(message, PointCloud):
                scan = pointcloud_to_scan(message, beams=self.options.cloud_beams)
            if self.pose is None:
                self.scans_without_pose += 1
            else:
                self.mapper.observe_scan(scan, self.pose.then(scan.mount, scan.frame_id))
        elif isinstance(message, CameraFrame):
            self.frame = message
            self.last["camera"] = message.stamp
        elif isinstance(message, Detections):
            self.mapper.observe_detections(message)

    def reset_map(self) -> None:
        """A fresh map (a new episode); the latest pose and frame are kept."""
        self.mapper = ExplorationMapper(self.options.mapping)

    def observation(
        self, *, camera: bool, map_image: bool = True, decision: Decision | None = None, keep: ViewpointFilter | None = None,
        first: ViewpointFilter | None = None,
    ) -> dict[str, np.ndarray]:
        """The state at the latest pose: the mapper's keys (``map_image`` only with
        ``map_image``), ``pixels`` (with ``camera``), and the candidates of ``decision`` where one is given
        (else the mapper's, none of them ruled out by ``keep``, those ``first`` marks first)."""
        observation = self.mapper.observation(self.pose, candidates=decision is None, image=map_image, keep=keep, first=first)
        if camera:
            observation[keys.PIXELS] = square_image(self.frame.image, self.options.camera_size)
        if decision is not None:
            observation[keys.CANDIDATES] = np.asarray(decision.candidates, dtype=np.float32)
            observation[keys.CANDIDATE_MASK] = np.asarray(decision.mask, dtype=bool)
        return observation
