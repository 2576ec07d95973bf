"""Drives on disk: Virtual KITTI 2 and KITTI odometry readers, the vKITTI2 writer, sensor files."""

from sbev.datasets.drive import Drive, open_drive

__all__ = ["Drive", "open_drive"]
