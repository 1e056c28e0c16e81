"""claim_domain: concurrent runs on one machine never share a ROS_DOMAIN_ID."""

import fcntl
import os
import subprocess
import sys
import tempfile

from vpc_ros.tools.dds_setup import (DOMAIN_IDS, PROFILE_VARIABLES, claim_domain, shm_warning,
                                     with_transport_profile)

CLAIM = ('import sys; from vpc_ros.tools.dds_setup import claim_domain; '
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


def test_the_transport_profile_is_set_unless_the_user_chose_one(tmp_path):
    (tmp_path / 'fastdds_shm.xml').write_text('<profiles/>')
    env = with_transport_profile({'PATH': '/bin'}, [tmp_path / 'missing', tmp_path])
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(tmp_path / 'fastdds_shm.xml')
    for name in PROFILE_VARIABLES:
        mine = {name: '/etc/my_profile.xml'}
        assert with_transport_profile(mine, [tmp_path]) == mine
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in with_transport_profile({}, [tmp_path / 'missing'])


def test_the_shipped_profile_is_found_and_is_fast_dds_xml():
    import xml.etree.ElementTree as ET
    from vpc_ros.tools.run import config_dirs
    profile = with_transport_profile({}, config_dirs())['FASTRTPS_DEFAULT_PROFILES_FILE']
    root = ET.parse(profile).getroot()
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    sizes = [int(e.text) for e in root.iterfind('.//f:transport_descriptor/f:segment_size', ns)]
    assert sizes and min(sizes) >= 2 * 640 * 480 * 4      # two depth images fit


def test_a_dev_shm_smaller_than_two_segments_is_said(tmp_path):
    from vpc_ros.tools.run import config_dirs
    env = with_transport_profile({}, config_dirs())           # the shipped profile: 256 MiB segments
    line = shm_warning(env, shm_bytes=64 * 2**20)              # Docker's default /dev/shm
    assert line.startswith('/dev/shm holds 64 MiB, less than two 256 MiB') and 'SIGBUS' in line, line
    assert shm_warning(env, shm_bytes=512 * 2**20) is None
    assert shm_warning({}, shm_bytes=1) is None                # no profile: Fast DDS's own sizes
    (tmp_path / 'bad.xml').write_text('<profiles')
    assert shm_warning({'FASTRTPS_DEFAULT_PROFILES_FILE': str(tmp_path / 'bad.xml')}, shm_bytes=1) is None
