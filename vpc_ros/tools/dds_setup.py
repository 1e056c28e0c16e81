"""The DDS side of a bring-up on this machine: a domain of its own, a transport for large images.

Discovery is kept on localhost, so runs on one machine meet only when they
share a domain.  Two runs started at the same time with random domains
sometimes do, and then record each other's topics.  claim_domain() takes a
free domain and holds a lock file for it (in the temporary directory) for
the rest of the process, so concurrent runs of vpc_demo, the benchmarks and
the tests never share one; the lock goes with the process, even on a crash.
with_transport_profile() points Fast DDS at config/fastdds_shm.xml (shared
memory with a segment large enough for a depth image) unless the user chose
a profile; shm_warning() says when /dev/shm is too small for its segments.
"""

import fcntl
import os
import random
import tempfile
import xml.etree.ElementTree as ET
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


def shm_warning(env, shm='/dev/shm', shm_bytes=None):
    """One line when ``shm`` holds less than two shared-memory segments of ``env``'s profile, else None.

    ``shm_bytes``: the size of ``shm`` (default: from statvfs); two: the simulator's segment
    and one more fill up.  A segment is a file in /dev/shm, taking memory as it is written:
    past the filesystem's size the writing node dies of SIGBUS (Docker's default: 64 MiB).
    """
    path = next((env[name] for name in PROFILE_VARIABLES if env.get(name)), None)
    try:
        root = ET.parse(path).getroot() if path else None
    except (OSError, ET.ParseError):
        return None
    sizes = [] if root is None else [int(e.text) for e in root.iter()
                                     if e.tag.endswith('segment_size') and (e.text or '').isdigit()]
    if not sizes:
        return None
    if shm_bytes is None:
        try:
            st = os.statvfs(shm)
        except OSError:
            return None
        shm_bytes = st.f_blocks * st.f_frsize
    need = 2 * max(sizes)
    if shm_bytes >= need:
        return None
    return (f'{shm} holds {shm_bytes / 2**20:.0f} MiB, less than two {max(sizes) / 2**20:.0f} MiB '
            f'shared-memory segments of {path}: nodes may die of SIGBUS (Docker: --shm-size=1g)')
