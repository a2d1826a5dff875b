"""Importers of real robot recordings into survey workspaces: ``rosbag`` (ROS 2 / ROS 1
bags from the Spot ROS 2 driver) and ``spot`` (Spot SDK ``ImageResponse`` files); what
they share is in ``common``."""
