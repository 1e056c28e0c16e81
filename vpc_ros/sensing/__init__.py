"""Real-sensor front-ends as pure code (numpy / OpenCV / scipy, no ROS).

A square fiducial marker as the landmark (geometry, rendering, detection, depths from its pose)
and a laser scan (ray casting, circle fitting, association of the fitted posts).
"""
