"""Visual Predictive Control (VPC) for a differential-drive robot with a pan camera."""

from threadpoolctl import threadpool_limits

# The VPC matrices are small (a few hundred rows): a multi-threaded BLAS only adds
# synchronisation.  Measured on the project's 2-core machine under load: J'J for
# a 480 x 180 Jacobian takes 16 ms with 2 OpenBLAS threads, 0.3 ms with one.
threadpool_limits(limits=1, user_api='blas')
