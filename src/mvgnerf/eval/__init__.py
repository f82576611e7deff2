"""Evaluation of poses, meshes and images against ground truth.

This package may import :mod:`mvgnerf.data` only, never another stage.
"""
