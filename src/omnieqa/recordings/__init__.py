"""Recordings (360 videos and ROS bags) read as episodes."""
