"""Topic names of a log (written by the simulator, expected by the readers of every stage)."""

from __future__ import annotations

from da4ad.io.config import StrictModel


class TopicConfig(StrictModel):
    """Topic names; ``{camera}`` stands for the camera name."""

    imu: str = "/imu/data"
    image: str = "/camera/{camera}/image/compressed"
    camera_info: str = "/camera/{camera}/camera_info"
    lidar: str = "/lidar/points"
    gnss: str = "/gnss/fix"
    ground_truth: str = "/ground_truth/odometry"
    tf_static: str = "/tf_static"

    def images(self, cameras: list[str]) -> list[str]:
        return [self.image.format(camera=c) for c in cameras]

    def camera_infos(self, cameras: list[str]) -> list[str]:
        return [self.camera_info.format(camera=c) for c in cameras]
