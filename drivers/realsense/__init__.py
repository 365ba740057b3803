"""The RealSense D435: pure core (`core`), pyrealsense2 shell (`driver`), software camera (`software`), node."""
