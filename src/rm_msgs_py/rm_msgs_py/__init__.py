"""The wire contract of Relational Mimic: topic names, QoS profiles and numpy<->ROS message conversions over standard ROS 2 types."""
