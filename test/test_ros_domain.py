"""claim_domain: concurrent runs on one machine never share a ROS_DOMAIN_ID."""

import fcntl
import os
import subprocess
import sys
import tempfile

from vpc_ros.tools.ros_domain import DOMAIN_IDS, claim_domain

CLAIM = ('import sys; from vpc_ros.tools.ros_domain import claim_domain; '
         'print(claim_domain(), flush=True); sys.stdin.read()')


def test_concurrent_processes_get_different_domains():
    """Ten processes alive at once, each holding its claim, plus this one: all different."""
    procs = [subprocess.Popen([sys.executable, '-c', CLAIM], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True) for _ in range(10)]
    try:
        domains = [int(p.stdout.readline()) for p in procs]
        mine = claim_domain()
    finally:
        for p in procs:
            p.communicate('')
    assert len(set(domains + [mine])) == 11
    assert all(d in DOMAIN_IDS for d in domains + [mine])


def test_a_domain_is_free_again_after_its_process_exits():
    first = subprocess.run([sys.executable, '-c', CLAIM], input='', capture_output=True, text=True,
                           check=True)
    # the lock went with the process: claiming exactly that domain's lock succeeds here
    domain = int(first.stdout)
    fd = os.open(os.path.join(tempfile.gettempdir(), f'vpc_ros_domain_{domain}.lock'), os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    finally:
        os.close(fd)


def test_a_requested_domain_is_used_as_given():
    assert claim_domain(42) == 42
