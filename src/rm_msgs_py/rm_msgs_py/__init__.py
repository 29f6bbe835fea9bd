"""The wire contract of Relational Mimic: topic names, QoS profiles and numpy<->ROS message conversions over
standard ROS 2 types, plus the configuration and runtime helpers every node shares.

Modules: ``topics`` (names), ``qos`` (profiles), ``convert`` (conversions + validation), ``errors``,
``config`` (dataclass -> CLI / ROS parameters / YAML), ``runtime`` (seeding, device, node main, ROS domains).
``rm_msgs_py.topics``/``config``/``errors`` import without rclpy; ``qos``/``convert`` need ROS 2 Jazzy.
"""

from rm_msgs_py.errors import ConfigError, MessageValidationError

__all__ = ["ConfigError", "MessageValidationError"]
