"""vpc_controller with the landmark filter, over DDS: it predicts with the commands it published.

The stamps are a little ahead of the node clock, so each command applies exactly from the
stamp it answers; the robot moves by the exact kinematics (conftest.integrate) under the
commands the node published, a refused feature set in between (answered with zero velocity).
With measurement noise told as tiny, only the right motion explains the next measurement.
"""

import numpy as np

from conftest import integrate
from test_controller_inputs import Rig, values
from vpc_ros.core.landmark_filter import LandmarkFilter
from vpc_ros.nodes.messages import features_message, stamp_key

FILTER = ['landmark_filter.enabled:=true', 'landmark_filter.feature_noise:=0.01',
          'landmark_filter.depth_noise:=0.001', 'controller.input_wait:=0.0']


def test_the_filter_predicts_with_the_commands_applied_between_the_stamps(ros):
    rig = Rig(ros, FILTER)
    t0 = rig.now() + 0.6                                     # ahead of the node clock (< 1 s)
    p0 = rig.state[3]
    rig.joints(t0, ['pan_joint'], [p0], [0.0])
    rig.spin_until(lambda: rig.controller.joints.newest('pan_joint') is not None)
    f0, z0 = rig.features(t0)
    status, q0 = rig.answer(t0)
    assert values(status)['mode'] == 'vpc' and values(status)['filter_nis'] == '', status.message
    assert q0[0] > 0.1 or abs(q0[1]) > 0.05                  # the base moves
    bad = f0.copy()
    bad[0, 0] = np.nan                                       # t0 + 0.2: refused, zero velocity from then
    rig.pub_f.publish(features_message(bad, z0, rig.stamp(t0 + 0.2)))
    status, command = rig.answer(t0 + 0.2)
    assert values(status)['mode'] == 'stop' and not command.any()
    rig.state = integrate(rig.state, [q0], 0.2)[-1]          # q0 for 0.2 s, then at rest
    rig.joints(t0 + 0.4, ['pan_joint'], [rig.state[3]], [0.0])
    key = stamp_key(rig.stamp(t0 + 0.4))
    rig.spin_until(lambda: rig.controller.joints.newest('pan_joint') >= key)
    f1, z1 = rig.features(t0 + 0.4)
    status, _ = rig.answer(t0 + 0.4)
    assert values(status)['filter_resets'] == '0', status.message
    assert float(values(status)['filter_nis']) < 1e-3
    # held for the whole 0.4 s (no command history), q0 would not explain the measurement
    sc = rig.scenario
    alt = LandmarkFilter(sc.mounting, sc.intrinsics.focal_length, 0.01, 0.001)
    alt.correct(f0, z0, p0)
    alt.predict(q0[0], q0[1], 0.4)
    alt.correct(f1, z1, rig.state[3])
    assert alt.resets == 1 or alt.nis > 100.0
    rig.controller.destroy_node()
