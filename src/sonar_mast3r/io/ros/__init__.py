"""ROS recordings (ROS 1 ``.bag``, ROS 2 ``.db3`` / ``.mcap``) -> :class:`Dataset`.

See :func:`read_recording` and ``docs/importers.md``.
"""

from sonar_mast3r.io.ros.reader import (
    ROS_SUFFIXES,
    RecordingInfo,
    RosImportConfig,
    StreamReport,
    TopicInfo,
    inspect_recording,
    is_ros_recording,
    read_recording,
)

__all__ = [
    "ROS_SUFFIXES",
    "RecordingInfo",
    "RosImportConfig",
    "StreamReport",
    "TopicInfo",
    "inspect_recording",
    "is_ros_recording",
    "read_recording",
]
