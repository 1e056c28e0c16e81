"""Renderer and feature extractor with real OpenCV: exact features in, extracted features out."""


import numpy as np
import pytest

from vpc_ros.core.closed_loop import measure_features, run_closed_loop
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.vision import FeatureExtractor, render
from vpc_ros.vision.extractor import assign

RADIUS = 4.0                    # px, the schema default of simulator.marker_radius
START = 'robot.initial_pose:=[0.0, -1.5, 0.0, 0.3]'


@pytest.fixture(scope='module')
def scenario():
    return load_scenario(None, [START])


def extractor_for(scenario):
    p = scenario.params
    return FeatureExtractor(scenario.intrinsics, scenario.desired_features(),
                            p['feature_extractor.threshold'], p['feature_extractor.min_area'])


def visible_poses(scenario, count, seed, margin=12.0):
    """Random robot states from which every landmark point is in the image, ``margin`` px inside."""
    rng = np.random.default_rng(seed)
    half = np.array([scenario.intrinsics.height, scenario.intrinsics.width]) / 2.0 - margin
    poses = []
    while len(poses) < count:
        state = rng.uniform([-0.5, -2.0, -0.4, -0.6], [3.5, 1.0, 0.4, 0.6])
        features, depth = measure_features(scenario, state)
        if np.all(depth > 0.5) and np.all(np.abs(features) < half):
            poses.append(state)
    return poses


def errors_at(scenario, poses, radius=RADIUS, noise=0.0, blur=0, seed=0):
    """Max feature error (px) and max relative depth error per pose, each from a fresh extractor."""
    rng = np.random.default_rng(seed)
    feature_err, depth_err = [], []
    for state in poses:
        features, depth = measure_features(scenario, state)
        mono, depth_image = render(features, depth, scenario.intrinsics, radius, noise, blur, rng)
        result = extractor_for(scenario).extract(mono, depth_image)
        assert result.ok, result.status
        assert result.status == 'ok' and result.blob_count == len(features)
        feature_err.append(np.abs(result.features - features).max())
        depth_err.append(np.abs(result.depths / depth - 1.0).max())
    return max(feature_err), max(depth_err)


@pytest.mark.parametrize('radius, bound', [(2.0, 0.02), (4.0, 0.01), (8.0, 0.01)])
def test_exact_features_recovered_at_random_poses(scenario, radius, bound):
    feature_err, depth_err = errors_at(scenario, visible_poses(scenario, 40, seed=1), radius)
    print(f'radius {radius} px: max feature error {feature_err:.4f} px, max depth error {depth_err:.1e}')
    # measured: 0.0091 px (r = 2), 0.0037 px (r = 4), 0.0016 px (r = 8)
    assert feature_err < bound
    assert depth_err < 1e-6                         # float32 depth image


def test_noise_and_blur_keep_the_error_small(scenario):
    poses = visible_poses(scenario, 60, seed=2)
    feature_err, depth_err = errors_at(scenario, poses, noise=10.0, blur=3, seed=3)
    print(f'noise 10, blur 3: max feature error {feature_err:.3f} px')
    # measured 0.09 px over 200 poses (max); bound with margin, well below half a pixel
    assert feature_err < 0.25
    assert depth_err < 1e-6


def test_order_is_kept_along_a_closed_loop_run(scenario):
    run = run_closed_loop(scenario, max_steps=20)
    states = [record.state for record in run.steps] + [run.final_state]
    assert len(states) == 21
    extractor = extractor_for(scenario)
    for k, state in enumerate(states):
        features, depth = measure_features(scenario, state)
        result = extractor.extract(*render(features, depth, scenario.intrinsics, RADIUS))
        assert result.ok, f'step {k}: {result.status}'
        np.testing.assert_allclose(result.features, features, atol=0.01, err_msg=f'step {k}')
        np.testing.assert_allclose(result.depths, depth, rtol=1e-6, err_msg=f'step {k}')
        if k == 0:
            # from now on the order can only come from tracking: a scrambled S* would mislead it
            extractor.desired = extractor.desired[[2, 0, 3, 1]]


def test_order_falls_back_to_the_pattern_when_tracking_is_lost(scenario):
    extractor = extractor_for(scenario)
    near, far = visible_poses(scenario, 2, seed=4)
    for state in (near, far, near):
        features, depth = measure_features(scenario, state)
        result = extractor.extract(*render(features, depth, scenario.intrinsics, RADIUS))
        assert result.ok, result.status
        np.testing.assert_allclose(result.features, features, atol=0.01)


def test_assignment_never_returns_a_wrong_order_as_unambiguous():
    """Random 3-D landmarks seen from random poses: the S* pattern gives the right order or 'ambiguous'."""
    rng = np.random.default_rng(5)
    right = ambiguous = 0
    for _ in range(4):
        points = np.column_stack((rng.uniform(4.8, 5.6, 6), rng.uniform(-0.5, 0.5, 6),
                                  rng.uniform(0.1, 0.9, 6)))
        sc = load_scenario(None, [START, f'landmark.points:={points.ravel().tolist()}'])
        desired = sc.desired_features()
        for _ in range(600):
            state = rng.uniform([-2.0, -3.0, -1.2, -1.0], [4.0, 3.0, 1.2, 1.0])
            features, depth = measure_features(sc, state)
            if np.any(depth < 0.3) or np.any(np.abs(features) > [235.0, 315.0]):
                continue
            perm, unambiguous = assign(desired, features)
            if unambiguous:
                assert np.array_equal(perm, np.arange(6)), state
                right += 1
            else:
                ambiguous += 1
    assert right > 20 and ambiguous > 0


@pytest.mark.parametrize('speckle', ('corners', 'band', 'around'))
def test_labels_wider_than_16_bits_give_the_same_features(scenario, speckle):
    """Bright single pixels (below min_area): in the image corners, which spread the labelled
    crop over the whole image (more possible components than 16-bit labels count); 32 000 in a
    checkerboard band above the blobs (16-bit labels, many used); 75 000 all around the blobs
    (more than 16-bit labels count). The features and depths are those of the clean image."""
    features, depth = measure_features(scenario, scenario.initial_state)
    mono, depth_image = render(features, depth, scenario.intrinsics, RADIUS)
    clean = extractor_for(scenario).extract(mono, depth_image)
    speckled = mono.copy()
    assert not speckled[:200].any() and not speckled[280:].any()   # the blobs are in between
    assert not speckled[:, :280].any() and not speckled[:, 360:].any()
    if speckle == 'corners':
        speckled[[0, 0, -1, -1], [0, -1, 0, -1]] = 255
    else:
        speckled[:200:2, ::2] = 255
    if speckle == 'around':
        speckled[280::2, ::2] = 255
        speckled[200:280:2, :280:2] = speckled[200:280:2, 360::2] = 255
    result = extractor_for(scenario).extract(speckled, depth_image)
    assert clean.ok and result.ok, (clean.status, result.status)
    np.testing.assert_array_equal(result.features, clean.features)
    np.testing.assert_array_equal(result.depths, clean.depths)


def test_three_blobs_is_not_ok(scenario):
    features, depth = measure_features(scenario, scenario.initial_state)
    mono, depth_image = render(features[:3], depth[:3], scenario.intrinsics, RADIUS)
    result = extractor_for(scenario).extract(mono, depth_image)
    assert not result.ok
    assert result.status == 'found 3 blobs, expected 4'
    assert result.blob_count == 3
    assert np.all(np.isnan(result.features)) and np.all(np.isnan(result.depths))


def test_missing_depth_is_not_ok(scenario):
    features, depth = measure_features(scenario, scenario.initial_state)
    mono, depth_image = render(features, depth, scenario.intrinsics, RADIUS)
    extractor = extractor_for(scenario)
    result = extractor.extract(mono, np.full_like(depth_image, np.nan))
    assert not result.ok and result.status == 'no depth at blob 0'
    u, v = np.rint(scenario.intrinsics.to_pixels(features[2])).astype(int)
    depth_image[v - 6:v + 7, u - 6:u + 7] = np.nan       # point 2 has no depth reading
    result = extractor.extract(mono, depth_image)
    assert not result.ok and result.status == 'no depth at blob 2'
    assert np.all(np.isnan(result.features))


def depths_and_blob_readings(scenario, mono, depth_image):
    """The extracted depths (m) of an image pair and, per landmark point, the raw readings on its blob."""
    extractor = extractor_for(scenario)
    located = extractor.locate(mono)
    result = extractor.finish(located, depth_image)
    assert result.ok
    crop, labels, order, _, _, _ = located.labelled
    return result.depths, [depth_image[crop][labels == label] for label in order]


def test_depth_is_the_median_of_the_valid_readings_on_the_blob(scenario):
    """Each blob's depth is np.median of its finite, positive readings (odd and even counts)."""
    features, depth = measure_features(scenario, scenario.initial_state)
    mono, _ = render(features, depth, scenario.intrinsics, RADIUS)
    rng = np.random.default_rng(3)
    for trial in range(20):
        noisy = rng.uniform(1.0, 5.0, mono.shape).astype(np.float32)
        noisy[rng.random(mono.shape) < 0.2] = np.nan              # holes and invalid readings
        noisy[rng.random(mono.shape) < 0.1] = -1.0
        noisy[rng.random(mono.shape) < 0.05] = 0.0
        depths, readings = depths_and_blob_readings(scenario, mono, noisy)
        for z, values in zip(depths, readings):
            assert z == np.median(values[np.isfinite(values) & (values > 0)])


def test_depth_in_millimetres_is_the_median_of_the_nonzero_readings(scenario):
    """A uint16 depth image (16UC1, mm, 0 = none): each blob's depth (m) is np.median of its non-zero
    readings / 1000, and the rendered depth rounded to the mm comes back within half a mm."""
    from vpc_ros.vision.renderer import depth_to_millimetres
    features, depth = measure_features(scenario, scenario.initial_state)
    mono, depth_image = render(features, depth, scenario.intrinsics, RADIUS)
    result = extractor_for(scenario).extract(mono, depth_to_millimetres(depth_image))
    assert result.ok
    np.testing.assert_allclose(result.depths, depth, rtol=0, atol=0.5e-3 + 1e-7)
    rng = np.random.default_rng(4)
    for trial in range(10):
        noisy = rng.integers(1000, 5000, mono.shape, dtype=np.uint16)
        noisy[rng.random(mono.shape) < 0.3] = 0                   # no reading
        depths, readings = depths_and_blob_readings(scenario, mono, noisy)
        for z, values in zip(depths, readings):
            assert z == pytest.approx(np.median(values[values > 0]) * 1e-3, rel=1e-12)


def test_depth_to_millimetres_rounds_and_marks_no_reading_with_zero():
    from vpc_ros.vision.renderer import depth_to_millimetres
    depth = np.array([[1.2344, 1.2346, np.nan], [0.0, -1.0, 65.5354], [65.5356, 1e9, 0.0004]], np.float32)
    mm = depth_to_millimetres(depth)
    assert mm.dtype == np.uint16
    np.testing.assert_array_equal(mm, [[1234, 1235, 0], [0, 0, 65535], [0, 0, 0]])


def test_unusable_images_are_not_ok(scenario):
    features, depth = measure_features(scenario, scenario.initial_state)
    mono, depth_image = render(features, depth, scenario.intrinsics, RADIUS)
    extractor = extractor_for(scenario)
    cases = [
        (mono[:240, :320], depth_image, 'wrong image size: got 320x240, expected 640x480'),
        (mono, depth_image[:, :600], 'wrong depth image size: got 600x480, expected 640x480'),
        (np.dstack([mono] * 3), depth_image, 'wrong image size: got shape (480, 640, 3), expected 640x480'),
        (mono.astype(np.float32), depth_image, 'image must be mono8 (uint8); got float32'),
        (mono, np.zeros(mono.shape, np.int32),
         'depth image must be floating point (m) or uint16 (mm); got int32'),
    ]
    for image, depth_arg, status in cases:
        result = extractor.extract(image, depth_arg)
        assert not result.ok and result.status == status


def test_blob_on_the_border_is_not_ok(scenario):
    features, depth = measure_features(scenario, scenario.initial_state)
    features = features.copy()
    features[1] = [0.0, scenario.intrinsics.width / 2.0 - 1.0]     # 1 px from the left edge
    result = extractor_for(scenario).extract(*render(features, depth, scenario.intrinsics, RADIUS))
    assert not result.ok and 'touches the image border' in result.status


def test_extractor_rejects_bad_parameters(scenario):
    with pytest.raises(ConfigError, match='feature_extractor.threshold'):
        FeatureExtractor(scenario.intrinsics, scenario.desired_features(), threshold=255)
    with pytest.raises(ConfigError, match='feature_extractor.min_area'):
        FeatureExtractor(scenario.intrinsics, scenario.desired_features(), min_area=0)


def test_render_draws_anti_aliased_discs_and_their_depth(scenario):
    intr = scenario.intrinsics
    features = np.array([[10.3, -20.7], [-50.0, 60.25], [0.0, 400.0], [5.0, 5.0]])
    depth = np.array([2.0, 3.0, 2.0, -1.0])        # point 2 is outside the image, point 3 behind
    mono, depth_image = render(features, depth, intr, 5.0)
    assert mono.dtype == np.uint8 and mono.shape == (480, 640)
    assert depth_image.dtype == np.float32 and depth_image.shape == (480, 640)
    # exact pixel coverage: the grey levels of a disc sum to 255 times its area
    assert abs(mono.astype(float).sum() / 255.0 - 2 * np.pi * 25.0) < 0.5
    for (u, v), z in zip(intr.to_pixels(features[:2]), depth[:2]):
        patch = (slice(int(v) - 7, int(v) + 9), slice(int(u) - 7, int(u) + 9))
        assert mono[int(round(v)), int(round(u))] == 255
        assert np.all(depth_image[patch][mono[patch] > 0] == np.float32(z))
    # depth wherever a disc touches a pixel (also where the coverage rounds to grey level 0)
    assert np.all(np.isfinite(depth_image[mono > 0]))
    assert np.count_nonzero(np.isfinite(depth_image)) < 1.05 * np.count_nonzero(mono)
    # nearer discs hide farther ones in the depth image
    _, overlap = render(np.array([[0.0, 0.0], [0.0, 3.0]]), np.array([1.0, 4.0]), intr, 5.0)
    u, v = intr.to_pixels([0.0, 1.5])
    assert overlap[int(v), int(u)] == np.float32(1.0)


def test_render_noise_and_blur(scenario):
    intr = scenario.intrinsics
    features, depth = measure_features(scenario, scenario.initial_state)
    clean, _ = render(features, depth, intr, RADIUS)
    blurred, _ = render(features, depth, intr, RADIUS, blur=5)
    assert np.count_nonzero(blurred) > np.count_nonzero(clean)
    assert abs(int(blurred.astype(int).sum()) - int(clean.astype(int).sum())) < 0.01 * clean.sum()
    noisy, _ = render(features, depth, intr, RADIUS, noise_std=10.0, rng=np.random.default_rng(0))
    background = noisy[clean == 0].astype(float)
    assert 3.0 < background.mean() < 5.0           # |N(0, 10)| clipped at 0: mean 10 / sqrt(2 pi)
    with pytest.raises(ValueError, match='odd'):
        render(features, depth, intr, RADIUS, blur=4)


def reference_render(features, depth, intrinsics, marker_radius, blur=0):
    """The renderer as first written (whole float images), noise-free: the truth for the patch renderer."""
    import cv2

    from vpc_ros.vision.renderer import disc_coverage

    width, height = intrinsics.width, intrinsics.height
    image = np.zeros((height, width), dtype=np.float32)
    depth_image = np.full((height, width), np.nan, dtype=np.float32)
    pixels = intrinsics.to_pixels(np.asarray(features, dtype=float).reshape(-1, 2))
    depth = np.asarray(depth, dtype=float).reshape(-1)
    reach = marker_radius + 1.0
    for j in np.argsort(-depth, kind='stable'):
        (u, v), z = pixels[j], depth[j]
        if not (z > 0 and np.isfinite(u) and np.isfinite(v)):
            continue
        c0, c1 = max(int(np.floor(u - reach)), 0), min(int(np.ceil(u + reach)), width - 1)
        r0, r1 = max(int(np.floor(v - reach)), 0), min(int(np.ceil(v + reach)), height - 1)
        if c0 > c1 or r0 > r1:
            continue
        cover = disc_coverage((u, v), marker_radius, np.arange(r0, r1 + 1), np.arange(c0, c1 + 1))
        patch = image[r0:r1 + 1, c0:c1 + 1]
        np.maximum(patch, cover, out=patch)
        depth_image[r0:r1 + 1, c0:c1 + 1][cover > 1e-9] = z
    image *= 255.0
    if blur > 1:
        image = cv2.GaussianBlur(image, (blur, blur), 0)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), depth_image


def test_render_matches_the_whole_image_reference(scenario):
    """Random discs (overlapping, at and beyond the border, behind the camera): the same pixels."""
    intr = scenario.intrinsics
    rng = np.random.default_rng(11)
    for trial in range(150):
        n = int(rng.integers(1, 8))
        features = rng.uniform([-260.0, -340.0], [260.0, 340.0], (n, 2))
        if trial % 3 == 0:                              # a cluster: the discs overlap
            features[1:] = features[0] + rng.normal(0.0, 4.0, (n - 1, 2))
        depth = rng.uniform(-0.5, 5.0, n)
        radius = float(rng.choice([1.0, 2.5, 4.0, 7.3]))
        for blur in (0, 3):
            mono, depth_image = render(features, depth, intr, radius, blur=blur)
            ref_mono, ref_depth = reference_render(features, depth, intr, radius, blur)
            assert mono.dtype == np.uint8 and depth_image.dtype == np.float32
            np.testing.assert_array_equal(mono, ref_mono, err_msg=f'trial {trial}, blur {blur}')
            np.testing.assert_array_equal(depth_image, ref_depth, err_msg=f'trial {trial}, blur {blur}')


def test_render_noise_is_gaussian_and_drawn_per_frame(scenario):
    intr = scenario.intrinsics
    features, depth = measure_features(scenario, scenario.initial_state)
    clean, _ = render(features, depth, intr, RADIUS)
    rng = np.random.default_rng(3)
    first, _ = render(features, depth, intr, RADIUS, noise_std=10.0, rng=rng)
    second, _ = render(features, depth, intr, RADIUS, noise_std=10.0, rng=rng)
    assert np.count_nonzero(first != second) > 0.5 * first.size      # a new draw for every frame
    for noisy in (first, second):
        background = noisy[clean == 0].astype(float)
        # rint(N(0, 10)) clipped at 0: E[x] = 10 / sqrt(2 pi), E[x^2] = 100 / 2 (+ 1/24 from rounding)
        assert abs(background.mean() - 10.0 / np.sqrt(2.0 * np.pi)) < 0.1
        assert abs((background ** 2).mean() - 50.0) < 1.5
        assert np.all(noisy[clean == 255] >= 255 - 60)


def test_locate_then_finish_is_extract_also_when_frames_interleave(scenario):
    """The node locates a camera image before its depth image comes; frames may be finished in
    between (a depth image lost, a later pair first): the results are those of extract()."""
    frames = []
    for state in visible_poses(scenario, 3, seed=6):
        features, depth = measure_features(scenario, state)
        frames.append(render(features, depth, scenario.intrinsics, RADIUS))
    three = measure_features(scenario, scenario.initial_state)
    frames.append(render(three[0][:3], three[1][:3], scenario.intrinsics, RADIUS))
    order = [0, 1, 3, 2, 1]                        # the order the depth images complete the pairs
    sequential = extractor_for(scenario)
    expected = [sequential.extract(*frames[i]) for i in order]
    extractor = extractor_for(scenario)
    located = {i: extractor.locate(frames[i][0]) for i in (0, 1, 2, 3)}   # all images first
    for i, want in zip(order, expected):
        got = extractor.finish(located.pop(i) if i in located else extractor.locate(frames[i][0]),
                               frames[i][1])
        assert (got.ok, got.status, got.blob_count) == (want.ok, want.status, want.blob_count)
        np.testing.assert_array_equal(got.features, want.features)
        np.testing.assert_array_equal(got.depths, want.depths)
    assert expected[0].ok and expected[1].ok and not expected[2].ok
    # a bad depth image is reported as extract() reports it
    bad = extractor.finish(extractor.locate(frames[0][0]), frames[0][1][:10])
    assert bad.status == sequential.extract(frames[0][0], frames[0][1][:10]).status
    assert bad.status.startswith('wrong depth image size')
    # the track changes between locate and finish (here a reset, with a scrambled S* that only
    # the track would have overridden): finish orders the blobs as extract() would then
    for ex in (sequential, extractor):
        ex.reset()
        assert ex.extract(*frames[0]).ok
        ex.desired = ex.desired[[2, 0, 3, 1]]
    early = extractor.locate(frames[1][0])
    extractor.reset()
    sequential.reset()
    want = sequential.extract(*frames[1])
    got = extractor.finish(early, frames[1][1])
    assert want.ok and got.ok
    np.testing.assert_array_equal(got.features, want.features)
    assert not np.allclose(early.blobs[early.perm], want.features)     # the order located first is stale
