"""Topic names of a log as the stage readers take them: the simulator writes these names, and a
sensor profile (io/profile.py, ``SensorProfile.topic_config()``) produces them for any other log."""

from __future__ import annotations

from da4ad.io.config import StrictModel


class TopicConfig(StrictModel):
    """Topic names; ``{camera}`` stands for the camera name. ``camera_topics`` names the image
    and camera_info topics of cameras that do not follow the patterns (a profile's explicit
    cameras: camera name -> (image topic, camera_info topic or None))."""

    imu: str = "/imu/data"
    image: str = "/camera/{camera}/image/compressed"
    camera_info: str = "/camera/{camera}/camera_info"
    lidar: str = "/lidar/points"
    gnss: str = "/gnss/fix"
    ground_truth: str = "/ground_truth/odometry"
    tf_static: str = "/tf_static"
    camera_topics: dict[str, tuple[str, str | None]] = {}

    def image_topic(self, camera: str) -> str:
        explicit = self.camera_topics.get(camera)
        return explicit[0] if explicit is not None else self.image.format(camera=camera)

    def camera_info_topic(self, camera: str) -> str | None:
        explicit = self.camera_topics.get(camera)
        return explicit[1] if explicit is not None else self.camera_info.format(camera=camera)

    def images(self, cameras: list[str]) -> list[str]:
        return [self.image_topic(c) for c in cameras]

    def camera_infos(self, cameras: list[str]) -> list[str]:
        """The camera_info topics of ``cameras`` (cameras without one are left out)."""
        return [t for c in cameras if (t := self.camera_info_topic(c)) is not None]
