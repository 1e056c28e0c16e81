"""Visual Predictive Control (VPC) for a differential-drive robot with a pan camera."""

import ctypes
import ctypes.util

import scipy.linalg  # noqa: F401  (loads SciPy's own BLAS so that the limit below covers it)
from threadpoolctl import threadpool_limits

# The VPC matrices are small (a few hundred rows): a multi-threaded BLAS only adds
# synchronisation (its idle threads spin), so every BLAS loaded so far runs on one thread.
threadpool_limits(limits=1, user_api='blas')


def _keep_large_blocks_in_the_heap():
    """Raise glibc's mmap and trim thresholds (other C libraries are left alone).

    glibc hands blocks above 128 KiB back to the kernel on free (mmap/munmap), so every
    Jacobian-sized numpy temporary (a few hundred KiB) page-faults afresh on each use.
    """
    name = ctypes.util.find_library('c')
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    mallopt(m_mmap_threshold, 32 * 1024 * 1024)          # glibc's largest allowed value
    mallopt(m_trim_threshold, 128 * 1024 * 1024)


_keep_large_blocks_in_the_heap()
