"""The DDS side of a bring-up on this machine: a domain of its own, a transport for large images.

Discovery is kept on localhost, so runs on one machine meet only when they
share a domain.  Two runs started at the same time with random domains
sometimes do, and then record each other's topics.  claim_domain() takes a
free domain and holds a lock file for it (in the temporary directory) for
the rest of the process, so concurrent runs of vpc_demo, the benchmarks and
the tests never share one; the lock goes with the process, even on a crash.
with_transport_profile() points Fast DDS at config/fastdds_shm.xml (shared
memory with a segment large enough for a depth image) unless the user chose
a profile.
"""

import fcntl
import os
import random
import tempfile
from pathlib import Path

DOMAIN_IDS = range(100, 200)
_held = []          # open lock files: one domain per process, held until exit


def claim_domain(requested=None):
    """``requested`` as given, or a random domain in 100..199 no other run on this machine holds."""
    if requested is not None:
        return int(requested)
    for domain in random.sample(DOMAIN_IDS, len(DOMAIN_IDS)):
        path = os.path.join(tempfile.gettempdir(), f'vpc_ros_domain_{domain}.lock')
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held.append(fd)
        return domain
    raise RuntimeError(f'every ROS_DOMAIN_ID in {DOMAIN_IDS.start}..{DOMAIN_IDS.stop - 1} is held by '
                       'another run on this machine')


PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def with_transport_profile(env, config_dirs):
    """``env`` plus Fast DDS's profile file config/fastdds_shm.xml, unless the user set one.

    ``config_dirs``: folders that may hold the shipped config files (tools.run.config_dirs()).
    """
    if any(env.get(name) for name in PROFILE_VARIABLES):
        return dict(env)
    for folder in config_dirs:
        profile = Path(folder) / 'fastdds_shm.xml'
        if profile.is_file():
            return dict(env, FASTRTPS_DEFAULT_PROFILES_FILE=str(profile))
    return dict(env)
