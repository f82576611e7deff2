"""Cameras, poses, rays, the workspace and the readers of foreign formats.

This package imports no stage. See :mod:`mvgnerf.data.camera` for the one camera
convention used throughout mvgnerf.
"""
