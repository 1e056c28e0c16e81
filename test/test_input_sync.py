"""input_sync: joint angles and obstacles at an image stamp, against hand computation."""

import math

import numpy as np
import pytest

from vpc_ros.core.input_sync import NS, JointHistory, ObstacleHistory

PAN = 'pan_joint'


def ns(seconds):
    return int(round(seconds * NS))


def history(tolerance=0.1, samples=((1.0, 0.2, 0.0), (1.02, 0.3, 0.0)), **kw):
    h = JointHistory([PAN, 'tilt_joint'], tolerance, **kw)
    for t, p, v in samples:
        assert h.add(ns(t), [PAN], [p], [v]) == ([PAN], [])
    return h


def test_a_held_stamp_gives_the_stored_angle_exactly():
    h = history(samples=((0.5, 0.1234567891234, 0.0), (1.0, -0.3, 0.0)))
    assert h.at(PAN, ns(0.5)) == (0.1234567891234, '')
    assert h.at(PAN, ns(1.0)) == (-0.3, '')


def test_between_two_samples_linear_interpolation():
    h = history(samples=((1.0, 0.2, 5.0), (1.02, 0.3, -5.0)))      # velocities ignored between
    value, why = h.at(PAN, ns(1.005))
    assert why == '' and value == pytest.approx(0.2 + 0.1 * 0.25, abs=1e-12)
    value, _ = h.at(PAN, ns(1.015))
    assert value == pytest.approx(0.2 + 0.1 * 0.75, abs=1e-12)


def test_after_the_newest_extrapolation_with_velocity_up_to_the_tolerance():
    h = history(tolerance=0.1, samples=((1.0, 0.2, 0.0), (1.02, 0.3, 0.5)))
    value, why = h.at(PAN, ns(1.02 + 0.06))
    assert why == '' and value == pytest.approx(0.3 + 0.5 * 0.06, abs=1e-12)
    value, why = h.at(PAN, ns(1.02 + 0.1))                       # exactly the tolerance
    assert why == '' and value == pytest.approx(0.3 + 0.5 * 0.1, abs=1e-12)
    value, why = h.at(PAN, ns(1.02 + 0.1001))
    assert value is None and 'older than 0.1 s' in why and PAN in why


def test_without_velocity_extrapolation_holds_the_angle():
    h = JointHistory([PAN], 0.1)
    assert h.add(ns(2.0), [PAN], [0.7], []) == ([PAN], [])
    assert h.at(PAN, ns(2.05)) == (0.7, '')


def test_before_the_history_and_without_any_sample_refused():
    h = history()
    value, why = h.at(PAN, ns(0.99))
    assert value is None and 'before the oldest' in why
    value, why = h.at('tilt_joint', ns(1.0))
    assert value is None and why == "waiting for joint_states 'tilt_joint'"


def test_a_gap_wider_than_twice_the_tolerance_refused():
    h = history(tolerance=0.1, samples=((1.0, 0.2, 0.0), (1.2, 0.4, 0.0)))   # 0.2 s = 2 x 0.1: ok
    value, why = h.at(PAN, ns(1.1))
    assert why == '' and value == pytest.approx(0.3, abs=1e-12)
    h = history(tolerance=0.1, samples=((1.0, 0.2, 0.0), (1.21, 0.4, 0.0)))
    value, why = h.at(PAN, ns(1.1))
    assert value is None and 'gap of 0.210 s' in why
    h = history(tolerance=0.1, samples=((1.0, 0.2, 0.0), (1.21, 0.4, 0.0)), max_gap=0.5)
    assert h.at(PAN, ns(1.105))[0] == pytest.approx(0.2 + 0.2 * 0.5, abs=1e-12)


def test_out_of_order_and_repeated_stamps_refused_and_counted():
    h = history(samples=((1.0, 0.2, 0.0), (1.02, 0.3, 0.0)))
    stored, why = h.add(ns(1.01), [PAN], [9.0], [])
    assert stored == [] and 'older stamp' in why[0]
    stored, why = h.add(ns(1.02), [PAN], [9.0], [])
    assert stored == [] and 'repeated stamp' in why[0]
    assert h.refused == 2
    # the same message again (delivered or published twice): a duplicate, not a refusal
    assert h.add(ns(1.02), [PAN], [0.3], [0.0]) == ([], [])
    assert h.refused == 2 and h.duplicates == 1 and h.ignored == 0
    assert h.at(PAN, ns(1.01))[0] == pytest.approx(0.25, abs=1e-12)   # the history is unchanged


@pytest.mark.parametrize('names, positions, velocities, efforts, stamp, words', [
    ([PAN], [], [], [], 1.0, '0 positions for 1 names'),                   # legal message, no position
    ([PAN, 'wheel'], [0.1], [], [], 1.0, '1 positions for 2 names'),
    ([PAN], [0.1], [0.0, 1.0], [], 1.0, '2 velocities for 1 names'),
    ([PAN], [0.1], [], [1.0, 2.0], 1.0, '2 efforts for 1 names'),
    ([PAN, PAN], [0.1, 0.2], [], [], 1.0, 'listed twice'),
    ([PAN], [0.1], [], [], -1.0, 'negative stamp'),
    ([PAN], [math.nan], [], [], 1.0, 'non-finite position'),
    ([PAN], [math.inf], [], [], 1.0, 'non-finite position'),
    ([PAN], [0.1], [math.nan], [], 1.0, 'non-finite velocity'),
])
def test_each_malformed_message_refused_with_a_reason(names, positions, velocities, efforts, stamp, words):
    h = JointHistory([PAN], 0.1)
    stored, reasons = h.add(ns(stamp), names, positions, velocities, efforts)
    assert stored == [] and len(reasons) == 1 and words in reasons[0]
    assert h.refused == 1 and h.newest(PAN) is None


def test_values_that_are_no_sequences_are_refused_not_raised():
    h = JointHistory([PAN], 0.1)
    stored, reasons = h.add(ns(1.0), [PAN], None)
    assert stored == [] and reasons[0].startswith('malformed message') and h.refused == 1
    stored, reasons = h.add(ns(1.0), [PAN], ['a'])
    assert stored == [] and 'not a number' in reasons[0] and h.refused == 2


def test_other_joints_kept_apart_and_a_message_without_tracked_joints_ignored():
    h = JointHistory([PAN, 'tilt_joint'], 0.1)
    assert h.add(ns(1.0), ['wheel_l', PAN, 'wheel_r'], [5.0, 0.2, 6.0], [1.0, 0.0, 1.0]) == ([PAN], [])
    assert h.add(ns(1.01), ['wheel_l', 'wheel_r'], [5.0, 6.0]) == ([], [])
    assert h.ignored == 1 and h.refused == 0
    # a NaN of one joint refuses that joint's sample only
    stored, why = h.add(ns(1.02), [PAN, 'tilt_joint'], [0.3, math.nan], [])
    assert stored == [PAN] and 'tilt_joint' in why[0] and h.refused == 1
    assert h.at(PAN, ns(1.01))[0] == pytest.approx(0.25, abs=1e-12)


def test_the_history_keeps_the_last_samples_only():
    h = JointHistory([PAN], 0.1, keep=4)
    for i in range(10):
        h.add(ns(i * 0.01), [PAN], [float(i)], [])
    assert h.at(PAN, ns(0.06))[0] == 6.0
    assert h.at(PAN, ns(0.05))[0] is None                           # dropped: before the history


# -- obstacles -----------------------------------------------------------------------------------

def test_the_newest_obstacles_within_the_timeout():
    o = ObstacleHistory(0.5)
    assert o.at(ns(1.0)) == (None, 'waiting for obstacles')
    assert o.add(ns(1.0), [[1.0, 2.0, 0.3]]) == ''
    assert o.add(ns(1.1), [[1.5, 2.0, 0.3], [0.0, -1.0, 0.2]]) == ''
    circles, why = o.at(ns(1.6))                                     # 0.5 s old: still usable
    assert why == '' and circles.tolist() == [[1.5, 2.0, 0.3], [0.0, -1.0, 0.2]]
    circles, why = o.at(ns(1.0))                                     # newer than the image: used
    assert why == '' and len(circles) == 2
    circles, why = o.at(ns(1.6001))
    assert circles is None and why.startswith('obstacles older than 0.5 s')
    assert o.add(ns(1.2), np.zeros((0, 3))) == '' and o.at(ns(1.3))[0].shape == (0, 3)


@pytest.mark.parametrize('stamp, circles, words', [
    (1.0, [[np.nan, 0.0, 0.3]], 'non-finite'),
    (1.0, [[1.0, 0.0, 0.0]], 'radius <= 0'),
    (1.0, [[1.0, 0.0]], 'not a list'),
    (-0.5, [[1.0, 0.0, 0.3]], 'negative stamp'),
    (0.5, [[1.0, 0.0, 0.3]], 'older stamp'),
])
def test_malformed_obstacles_refused(stamp, circles, words):
    o = ObstacleHistory(0.5)
    assert o.add(ns(0.9), [[4.0, 4.0, 0.1]]) == ''
    assert words in o.add(ns(stamp), circles)
    assert o.refused == 1
    assert o.at(ns(1.0))[0].tolist() == [[4.0, 4.0, 0.1]]            # the good one is kept
