"""The law switch on the ROS side: the vpc_controller node and vpc_demo with controller.law ibvs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from ros_probe import CONFIG, Probe
from vpc_ros.core.closed_loop import make_controller, measure_features, run_closed_loop
from vpc_ros.core.ibvs import bounded_command, feature_jacobian
from vpc_ros.core.scenario import load_scenario
from vpc_ros.nodes.messages import PAN_JOINT, features_message, to_time
from vpc_ros.nodes.qos import RELIABLE
from vpc_ros.nodes.vpc_controller import VPCControllerNode
from vpc_ros.tools.run import resolve_config, run_rows
from vpc_ros.tools.trajectory_file import columns, read_csv, trajectory_header

BIN = Path(sys.executable).parent


def test_controller_node_runs_ibvs_without_waiting_for_obstacles(ros):
    # omega08 has the obstacle constraint on: the VPC would wait for obstacles, IBVS ignores them
    overrides = ['controller.use_ground_truth:=true', 'controller.law:=ibvs', 'controller.ibvs_gain:=0.7']
    ros('--params-file', CONFIG / 'omega08.yaml', *[a for o in overrides for a in ('-p', o)])
    scenario = load_scenario(CONFIG / 'omega08.yaml', overrides)
    node = VPCControllerNode()
    probe = Probe(node)
    for msg_type, topic in ((Twist, 'cmd_vel'), (Float64, 'pan_velocity'), (DiagnosticArray, 'vpc/status')):
        probe.listen(msg_type, topic)
    pub_f = probe.node.create_publisher(PoseArray, 'features/ground_truth', RELIABLE)
    pub_j = probe.node.create_publisher(JointState, 'joint_states', 10)
    for pub in (pub_f, pub_j):
        probe.wait_matched(pub)
    stamp = to_time(0.0)
    state = scenario.initial_state
    features, depth = measure_features(scenario, state)
    joint = JointState(name=[PAN_JOINT], position=[float(state[3])], velocity=[0.0])
    joint.header.stamp = stamp
    pub_j.publish(joint)
    pub_f.publish(features_message(features, depth, stamp))
    probe.spin_until(lambda: probe.inbox['cmd_vel'] and probe.inbox['pan_velocity']
                     and probe.inbox['vpc/status'])
    # the law, from its parts (the guard adds nothing at a first step away from the goal)
    jac = feature_jacobian(features, depth, state[3], scenario.mounting, scenario.intrinsics.focal_length)
    expected = bounded_command(jac, (features - scenario.desired_features()).reshape(-1), 0.7,
                               scenario.settings.bounds.lower, scenario.settings.bounds.upper)
    guarded = make_controller(scenario).solve(features, depth, state[3], np.zeros((0, 3)))
    np.testing.assert_allclose(guarded.command, expected, atol=1e-12)
    cmd, pan = probe.inbox['cmd_vel'][0], probe.inbox['pan_velocity'][0]
    np.testing.assert_allclose([cmd.linear.x, cmd.angular.z, pan.data], expected, atol=1e-9)
    status = probe.inbox['vpc/status'][0].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == DiagnosticStatus.OK and values['mode'] == 'vpc' and status.message == 'ibvs'
    node.destroy_node()


def test_vpc_demo_runs_ibvs_as_the_headless_loop(tmp_path):
    overrides = ['controller.law:=ibvs', 'controller.ibvs_gain:=2.0']
    scenario = load_scenario(resolve_config('omega03'), overrides)
    rows, _ = run_rows(run_closed_loop(scenario))
    reference = columns(trajectory_header(len(scenario.landmark)), rows)
    out = tmp_path / 'demo'
    result = subprocess.run([str(BIN / 'vpc_demo'), 'omega03', '--out', str(out), '--timeout', '240',
                             '--ground-truth', *[a for o in overrides for a in ('-p', o)]],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads((out / 'summary.json').read_text())
    table = read_csv(out / 'trajectory.csv')
    assert summary['converged'] and len(table['k']) == len(reference['k'])
    for name in ('x_r', 'y_r', 'theta_r', 'theta_p'):
        np.testing.assert_allclose(table[name], reference[name], atol=1e-9, err_msg=name)
    for name in ('v', 'omega_r', 'omega_p'):
        np.testing.assert_allclose(table[name][:-1], reference[name][:-1], atol=1e-9, err_msg=name)
