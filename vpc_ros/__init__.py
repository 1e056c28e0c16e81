"""Visual Predictive Control (VPC) for a differential-drive robot with a pan camera."""
