"""End to end: the four nodes as separate processes over DDS, in lockstep, against vpc_run.

vpc_demo brings the nodes up on an isolated domain, records the bag and
computes the report from it; the headless runner computes the same closed
loop without ROS.  The wrappers must add no drift: with the exact features
the trajectories agree to round-off, with the OpenCV feature extractor to
well under a millimetre.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config, run_rows
from vpc_ros.tools.trajectory_file import columns, read_csv, trajectory_header

BIN = Path(sys.executable).parent
STATE = ('x_r', 'y_r', 'theta_r', 'theta_p')
INPUTS = ('v', 'omega_r', 'omega_p')


@pytest.fixture(scope='module')
def headless():
    scenario = load_scenario(resolve_config('omega07'))
    run = run_closed_loop(scenario)
    rows, _ = run_rows(run)
    return scenario, columns(trajectory_header(len(scenario.landmark)), rows)


def demo(tmp_path, *extra):
    out = tmp_path / 'demo'
    result = subprocess.run([str(BIN / 'vpc_demo'), 'omega07', '--out', str(out), '--timeout', '240',
                             *extra], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return out, json.loads((out / 'summary.json').read_text()), read_csv(out / 'trajectory.csv')


def assert_same_run(table, reference, tol_state, tol_input):
    assert len(table['k']) == len(reference['k'])
    for name in STATE:
        np.testing.assert_allclose(table[name], reference[name], atol=tol_state, err_msg=name)
    for name in INPUTS:
        np.testing.assert_allclose(table[name][:-1], reference[name][:-1], atol=tol_input, err_msg=name)


def test_demo_with_exact_features_equals_the_headless_run(tmp_path, headless):
    scenario, reference = headless
    out, summary, table = demo(tmp_path, '--ground-truth')
    assert summary['converged'] and not summary['collision']
    assert summary['min_obstacle_clearance_m'] >= scenario.settings.safety_distance - 1e-6
    assert_same_run(table, reference, tol_state=1e-9, tol_input=1e-9)
    # the bag is a rosbag2 folder whose metadata ros2 bag reads
    meta = yaml.safe_load((out / 'bag' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    steps = summary['steps']
    for topic in ('/odom', '/joint_states', '/camera/image_raw', '/features/ground_truth', '/cmd_vel',
                  '/pan_velocity', '/vpc/status', '/vpc/predicted_path', '/obstacles', '/clock'):
        assert counts.get(topic, 0) >= steps, (topic, counts.get(topic))
    for node in ('simulator', 'obstacle_sensor', 'vpc_controller'):
        log = (out / 'logs' / f'{node}.log').read_text()
        assert 'Traceback' not in log, log


def test_demo_with_the_feature_extractor_reaches_the_goal_without_drift(tmp_path, headless):
    scenario, reference = headless
    _, summary, table = demo(tmp_path)
    assert summary['converged'] and not summary['collision']
    assert summary['min_obstacle_clearance_m'] >= scenario.settings.safety_distance - 1e-6
    # sub-pixel extraction error only: states within 1 mm / 1 mrad, inputs within 1e-3
    assert_same_run(table, reference, tol_state=1e-3, tol_input=1e-3)


REAL_SENSORS = ('simulator.landmark_style:=marker', 'feature_extractor.detector:=aruco',
                'feature_extractor.depth_source:=marker_pose', 'simulator.publish_depth:=false',
                'obstacle_sensor.source:=scan')


def test_demo_on_the_real_sensors_reaches_the_goal_without_collision(tmp_path, headless):
    """The marker, PnP depths and the scan's fitted circles over DDS: no depth image in the bag,
    the LaserScan in it; the goal reached (the loop converges in 55 steps, about a minute) with
    the clearance at the sampling instants at d_s less the fit error (docs/real_sensors.md)."""
    scenario, reference = headless
    out, summary, table = demo(tmp_path, *[a for o in REAL_SENSORS for a in ('-p', o)])
    assert summary['converged'] and not summary['collision'], summary
    # the fitted circles are the true ones to well under a millimetre (noise-free scan)
    assert summary['min_obstacle_clearance_m'] >= scenario.settings.safety_distance - 1e-3
    meta = yaml.safe_load((out / 'bag' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert counts.get('/scan', 0) >= summary['steps'] and counts.get('/obstacle_sensor/status', 0) >= 1
    assert counts.get('/features', 0) >= summary['steps']
    assert '/camera/depth/image_raw' not in counts
    # the marker's closed loop stays near the disc one (the same S*, sub-pixel corners)
    assert abs(summary['steps'] - len(reference['k'])) <= 10
    for node in ('simulator', 'obstacle_sensor', 'feature_extractor', 'vpc_controller'):
        log = (out / 'logs' / f'{node}.log').read_text()
        assert 'Traceback' not in log, log


def test_a_recorder_that_stalls_loses_nothing(tmp_path):
    """vpc_demo's recorder stopped (SIGSTOP) for 0.4 s early in the run, while the lockstep run
    goes on at full speed (about 1.5 MB of images a step): every step's messages are in the bag
    (config/fastdds_shm.xml keeps them for it, the recorder takes the backlog and vpc_demo waits
    for it; with Fast DDS's 16 MiB and 512-message defaults some 85 steps were lost)."""
    from vpc_ros.tools.bag_report import read_messages

    out = tmp_path / 'demo'
    proc = subprocess.Popen([str(BIN / 'vpc_demo'), 'omega07', '--out', str(out), '--timeout', '240'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED='1'))
    lines = []
    for line in proc.stdout:                      # the first step the demo shows: the run is on
        lines.append(line)
        if line.startswith('step'):
            proc.send_signal(signal.SIGSTOP)
            time.sleep(0.4)
            proc.send_signal(signal.SIGCONT)
            break
    lines += proc.stdout.readlines()
    assert proc.wait(timeout=300) == 0, ''.join(lines)
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['converged'], summary
    by_topic, dt = {}, load_scenario(resolve_config('omega07')).delta_t
    for topic, _, msg in read_messages(out / 'bag'):
        if topic == '/vpc/status':
            stamp = float({kv.key: kv.value for kv in msg.status[0].values}['stamp'])
        elif hasattr(msg, 'header'):
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        else:
            by_topic.setdefault(topic, []).append(None)
            continue
        by_topic.setdefault(topic, []).append(round(stamp / dt))
    steps = summary['steps']
    for topic in ('/odom', '/joint_states', '/camera/image_raw', '/camera/depth/image_raw', '/features',
                  '/features/ground_truth', '/vpc/status', '/vpc/predicted_path'):
        missing = sorted(set(range(steps)) - set(by_topic.get(topic, [])))
        assert not missing, (topic, missing)
    for topic in ('/cmd_vel', '/pan_velocity'):
        assert len(by_topic.get(topic, [])) >= steps, (topic, len(by_topic.get(topic, [])))
