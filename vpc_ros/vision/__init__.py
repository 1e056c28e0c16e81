"""Synthetic camera images of the landmark and feature extraction from them (no ROS import).

Pixel convention shared by both modules: ROS/OpenCV pixel coordinates [u, v]
(column right, row down) with pixel centres at integer values; centred image
features [X, Y] (px, X down, Y left) map to them by ``Intrinsics.to_pixels``.
"""

from vpc_ros.vision.extractor import ExtractionResult, FeatureExtractor
from vpc_ros.vision.renderer import render

__all__ = ['ExtractionResult', 'FeatureExtractor', 'render']
