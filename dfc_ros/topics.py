"""Topic names and message type names of the dfc system.

One place for them so that publishers, subscribers, the recorder and the bag tools agree. A
base module (no rclpy, no other dfc_ros import): the bag tools and training read bags with it
and must work without ROS. The QoS profiles are in ``nodes/qos.py``.
"""

from __future__ import annotations

TOPIC_SIM_STATE: str = "/dfc/sim_state"
TOPIC_FEATURES: str = "/dfc/features"
TOPIC_ACTION: str = "/dfc/action"
# What the robot receives when a channel relay (nodes/channel_node.py) sits on the link.
TOPIC_FEATURES_RX: str = "/dfc/features_rx"
# Opt-in pictures for people (``dfc run --images``, nodes/viewer_node.py): the observer's camera
# frame and the robot-side reconstruction from the received codewords. Not link traffic: the
# paper's bits and the run's byte counts leave them out.
TOPIC_CAMERA: str = "/dfc/camera"
TOPIC_RECONSTRUCTION: str = "/dfc/reconstruction"
IMAGE_TOPICS: tuple[str, ...] = (TOPIC_CAMERA, TOPIC_RECONSTRUCTION)

# ROS 2 type names (as written in MCAP schemas and by rclpy's get_topic_names_and_types).
TYPE_SIM_STATE: str = "dfc_msgs/msg/SimState"
TYPE_FEATURES: str = "dfc_msgs/msg/Features"
TYPE_ACTION: str = "dfc_msgs/msg/Action"
TYPE_IMAGE: str = "sensor_msgs/msg/Image"

TOPIC_TYPES: dict[str, str] = {
    TOPIC_SIM_STATE: TYPE_SIM_STATE,
    TOPIC_FEATURES: TYPE_FEATURES,
    TOPIC_ACTION: TYPE_ACTION,
    TOPIC_FEATURES_RX: TYPE_FEATURES,
}
