"""Message definitions that recordings may not carry, and the typestores built from them.

ROS 1 bags always embed their message definitions, most ROS 2 bags do too (MCAP, and SQLite
bags written by Iron or later); bags written by older ROS 2 distributions embed none. For those,
and for writing test bags, :func:`build_typestore` returns the standard ROS types plus the
marine-acoustics types below. The definitions were typed from the public message
specifications (field names, types and order are what matter on the wire):

* ``marine_acoustic_msgs`` 2.x: ``ProjectedSonarImage``, ``PingInfo``, ``SonarImageData``.
* ``acoustic_msgs/SonarImage``: the older single-message imaging-sonar scan.
* ``apl_msgs/RawData``: raw bytes a device sent or received (the APL Oculus driver publishes
  each Oculus network message this way).
* ``tf2_msgs/TFMessage`` for ROS 1 (the Noetic store of ``rosbags`` lacks it).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

#: Message type names this package understands, by role.
PROJECTED_SONAR_IMAGE = "marine_acoustic_msgs/msg/ProjectedSonarImage"
SONAR_IMAGE = "acoustic_msgs/msg/SonarImage"
RAW_DATA = "apl_msgs/msg/RawData"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
TF_LEGACY = "tf/msg/tfMessage"

SONAR_TYPES = (PROJECTED_SONAR_IMAGE, SONAR_IMAGE, RAW_DATA)
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)
TF_TYPES = (TF_MESSAGE, TF_LEGACY)
"""``tf/tfMessage`` is the pre-tf2 ROS 1 type (same layout)."""

_PING_INFO = """\
float32 frequency
float32 sound_speed
float32[] tx_beamwidths
float32[] rx_beamwidths
"""

_SONAR_IMAGE_DATA = """\
bool is_bigendian
uint32 DTYPE_UINT8=0
uint32 DTYPE_INT8=1
uint32 DTYPE_UINT16=2
uint32 DTYPE_INT16=3
uint32 DTYPE_UINT32=4
uint32 DTYPE_INT32=5
uint32 DTYPE_UINT64=6
uint32 DTYPE_INT64=7
uint32 DTYPE_FLOAT32=8
uint32 DTYPE_FLOAT64=9
uint32 dtype
uint32 beam_count
uint8[] data
"""

_PROJECTED_SONAR_IMAGE = """\
std_msgs/Header header
marine_acoustic_msgs/PingInfo ping_info
geometry_msgs/Vector3[] beam_directions
float32[] ranges
marine_acoustic_msgs/SonarImageData image
"""

_SONAR_IMAGE = """\
std_msgs/Header header
float32 frequency
float32 sound_speed
float32 azimuth_beamwidth
float32 elevation_beamwidth
float32[] azimuth_angles
float32[] elevation_angles
float32[] ranges
bool is_bigendian
uint8 data_size
uint8[] intensities
"""

_RAW_DATA = """\
std_msgs/Header header
uint8 DATA_OUT=0
uint8 DATA_IN=1
uint8 direction
uint8[] data
"""

_TF_MESSAGE = """\
geometry_msgs/TransformStamped[] transforms
"""

#: (type name, definition) in dependency order.
CUSTOM_DEFINITIONS: tuple[tuple[str, str], ...] = (
    ("marine_acoustic_msgs/msg/PingInfo", _PING_INFO),
    ("marine_acoustic_msgs/msg/SonarImageData", _SONAR_IMAGE_DATA),
    (PROJECTED_SONAR_IMAGE, _PROJECTED_SONAR_IMAGE),
    (SONAR_IMAGE, _SONAR_IMAGE),
    (RAW_DATA, _RAW_DATA),
    (TF_MESSAGE, _TF_MESSAGE),
)


def build_typestore(ros_version: Literal[1, 2] = 2):
    """Standard ROS types (Noetic for ROS 1, Humble for ROS 2) plus :data:`CUSTOM_DEFINITIONS`.

    Returns a ``rosbags.typesys.store.Typestore``.
    """
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    types = {k: v for k, v in _custom_types().items() if k not in store.fielddefs}
    store.register(types)  # (tf2_msgs is already in the ROS 2 store)
    return store


@lru_cache(maxsize=1)
def _custom_types() -> dict:
    """Parsed :data:`CUSTOM_DEFINITIONS` (parsing is slow; the result is immutable tuples)."""
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for name, text in CUSTOM_DEFINITIONS:
        types.update(get_types_from_msg(text, name))
    return types
