"""The fault-injection harness: the pure FaultInjector, then one DDS run of the nodes per fault.

Unit part: statistics of the injected faults against their definition (binomial and
chi-square bounds computed here, not tuned), delay and NaN / short placement, seeds.

End-to-end part: vpc_demo on omega07 (two obstacles) with the fault_injector between
the OpenCV feature extractor and the controller, every node its own process over DDS,
in lockstep.  Each run must end with the robot at the goal or stopped, no collision,
no crashed node, and every stop explained by a status; the checks read the bag (the
simulator's odometry is the ground truth of the robot, its odometry twist and joint
velocity at t_k+1 what was applied over step k) through vpc_ros.tools.bag_report.
"""

import dataclasses
import math

import numpy as np
import pytest

from vpc_ros.core.faults import FaultInjector, FaultSettings

S = np.array([[10.0, -20.0], [12.0, 30.0], [-40.0, 31.0], [-41.0, -22.0]])   # px
Z = np.array([3.0, 3.1, 3.2, 2.9])                                            # m


def run(settings, steps, trials=1):
    """Deliveries of ``steps`` messages (each step ``trials`` times) of features that encode the step."""
    injector = FaultInjector(settings)
    out = []
    for k in range(steps):
        for _ in range(trials):
            out.append(injector.push(k, S + k, Z + k))
    return injector, out


def binomial_bounds(n, p, z=5.0):
    """Counts outside these have probability < 1e-6 under Binomial(n, p) (normal approximation)."""
    sd = math.sqrt(n * p * (1.0 - p))
    return n * p - z * sd, n * p + z * sd


def test_pass_through_by_default():
    injector, out = run(FaultSettings(), 5)
    assert not FaultSettings().active
    for k, d in enumerate(out):
        assert d.faults == () and d.source == k
        np.testing.assert_array_equal(d.features, S + k)
        np.testing.assert_array_equal(d.depth, Z + k)
    assert injector.counts['received'] == injector.counts['delivered'] == 5


def test_drop_rate_is_twenty_percent_over_many_messages():
    n = 20000
    injector, out = run(FaultSettings(drop_probability=0.2, seed=7), n)
    dropped = sum(d.features is None for d in out)
    lo, hi = binomial_bounds(n, 0.2)
    assert lo < dropped < hi, dropped
    assert injector.counts['dropped'] == dropped
    assert injector.counts['delivered'] == n - dropped
    assert all(d.faults == ('dropped',) for d in out if d.features is None)
    # the drops are independent of the step: no two halves differ beyond chance
    first = sum(d.features is None for d in out[:n // 2])
    lo, hi = binomial_bounds(n // 2, 0.2)
    assert lo < first < hi
    # delivered messages are unchanged
    for d in out:
        if d.features is not None:
            np.testing.assert_array_equal(d.features, S + d.step)


def test_same_seed_same_faults_other_seed_other_faults():
    settings = FaultSettings(drop_probability=0.2, pixel_noise_std=1.0, depth_noise_fraction=0.05, seed=3)
    _, a = run(settings, 200)
    _, b = run(settings, 200)
    _, c = run(dataclasses.replace(settings, seed=4), 200)
    drops = [[d.features is None for d in out] for out in (a, b, c)]
    assert drops[0] == drops[1] and drops[0] != drops[2]
    for x, y in zip(a, b):
        if x.features is not None:
            np.testing.assert_array_equal(x.features, y.features)
            np.testing.assert_array_equal(x.depth, y.depth)


def test_faults_of_a_step_do_not_depend_on_what_came_before():
    settings = FaultSettings(drop_probability=0.3, pixel_noise_std=1.0, seed=11)
    _, whole = run(settings, 50)
    late = FaultInjector(settings)                # a restarted injector, from step 30 on
    for k in range(30, 50):
        d = late.push(k, S + k, Z + k)
        ref = whole[k]
        assert (d.features is None) == (ref.features is None), k
        if d.features is not None:
            np.testing.assert_array_equal(d.features, ref.features)


def test_a_step_sent_again_is_a_new_trial():
    """A lockstep simulator repeats an unanswered step: the repeat is dropped with the same odds."""
    n, trials = 4000, 3
    _, out = run(FaultSettings(drop_probability=0.5, seed=5), n, trials)
    by_step = np.array([d.features is None for d in out]).reshape(n, trials)
    all_dropped = int(by_step.all(axis=1).sum())
    lo, hi = binomial_bounds(n, 0.5 ** trials)     # independent trials: 1/8 of the steps lose all three
    assert lo < all_dropped < hi, all_dropped
    assert [d.step for d in out[:3]] == [0, 0, 0]


def test_noise_has_the_asked_statistics():
    n = 5000
    settings = FaultSettings(pixel_noise_std=1.0, depth_noise_fraction=0.05, seed=2)
    injector, out = run(settings, n)
    err_xy = np.array([d.features - (S + d.step) for d in out]).reshape(-1)
    ratio = np.array([d.depth / (Z + d.step) for d in out]).reshape(-1)
    m = err_xy.size                                    # 40000 samples: the std is known to 0.4 %
    assert abs(err_xy.mean()) < 5.0 / math.sqrt(m)
    assert abs(err_xy.std() - 1.0) < 5.0 * math.sqrt(0.5 / m)
    assert abs(ratio.mean() - 1.0) < 5.0 * 0.05 / math.sqrt(ratio.size)
    assert abs((ratio - 1.0).std() - 0.05) < 5.0 * 0.05 * math.sqrt(0.5 / ratio.size)
    # Gaussian: the fraction beyond 2 sigma is 4.55 %
    beyond = np.mean(np.abs(err_xy) > 2.0)
    lo, hi = binomial_bounds(m, 0.0455)
    assert lo / m < beyond < hi / m
    # X and Y noise and points independent: no correlation between coordinates
    e = np.array([d.features - (S + d.step) for d in out]).reshape(n, -1)
    corr = np.corrcoef(e, rowvar=False)
    assert np.all(np.abs(corr[~np.eye(corr.shape[0], dtype=bool)]) < 5.0 / math.sqrt(n))
    assert injector.counts['noisy'] == n
    assert all(d.faults == ('noisy',) for d in out)


def test_delay_delivers_the_features_of_an_earlier_step():
    injector, out = run(FaultSettings(delay_steps=2), 8)
    # steps 0 and 1 have no step two before them: the first step's features
    assert [d.source for d in out] == [0, 0, 0, 1, 2, 3, 4, 5]
    for d in out:
        np.testing.assert_array_equal(d.features, S + d.source)
        np.testing.assert_array_equal(d.depth, Z + d.source)
        assert d.faults == ('delayed',)
    assert injector.counts['delayed'] == injector.counts['delivered'] == 8


def test_delay_over_a_gap_and_a_repeat_uses_the_newest_step_before():
    injector = FaultInjector(FaultSettings(delay_steps=1))
    sources = [injector.push(k, S + k, Z + k).source for k in (0, 1, 1, 2, 5, 6)]
    assert sources == [0, 0, 0, 1, 2, 5]          # step 4 never came: 2 is the newest before it


def test_nan_and_short_only_where_asked():
    settings = FaultSettings(nan_steps=(3,), short_steps=(5, 6, 7))
    injector, out = run(settings, 10)
    for d in out:
        if d.step == 3:
            assert d.faults == ('nan',)
            assert np.all(np.isnan(d.features)) and np.array_equal(d.depth, Z + 3)
        elif d.step in (5, 6, 7):
            assert d.faults == ('short',)
            assert d.features.shape == (3, 2) and d.depth.shape == (3,)
            np.testing.assert_array_equal(d.features, (S + d.step)[:3])
        else:
            assert d.faults == ()
            np.testing.assert_array_equal(d.features, S + d.step)
    assert injector.counts['nan'] == 1 and injector.counts['short'] == 3


def test_settings_from_the_scenario_parameters():
    from vpc_ros.core.scenario import ConfigError, load_scenario
    from vpc_ros.tools.run import resolve_config

    config = resolve_config('omega07')
    settings = FaultSettings.from_params(load_scenario(config, [
        'fault_injector.drop_probability:=0.2', 'fault_injector.nan_steps:=[4, 9]',
        'fault_injector.seed:=12']).params)
    assert settings == FaultSettings(drop_probability=0.2, nan_steps=(4, 9), seed=12)
    assert settings.active and not FaultSettings.from_params(load_scenario(config).params).active
    for override, name in (('fault_injector.drop_probability:=1.5', 'fault_injector.drop_probability'),
                           ('fault_injector.pixel_noise_std:=-1.0', 'fault_injector.pixel_noise_std'),
                           ('fault_injector.delay_steps:=-1', 'fault_injector.delay_steps'),
                           ('fault_injector.short_steps:=[2, -3]', 'fault_injector.short_steps'),
                           ('fault_injector.seed:=0.5', 'fault_injector.seed'),
                           ('fault_injector.drop:=0.2', 'fault_injector.drop')):
        with pytest.raises(ConfigError, match=name.replace('.', r'\.')) as info:
            load_scenario(config, [override])
        assert '\n' not in str(info.value)
