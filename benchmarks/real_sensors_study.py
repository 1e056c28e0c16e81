"""The closed loop on the real-sensor front-ends, headless: marker, PnP depths, laser-scan circles.

    .venv/bin/python benchmarks/real_sensors_study.py            # every row, writes docs/real_sensors.md
    .venv/bin/python benchmarks/real_sensors_study.py --quick    # omega07 rows only, prints only

The loop of vpc_run (exact plant, the guarded controller) with the measurements of the nodes,
in Python and without DDS: features either exact (the disc landmark as vpc_run measures it) or
from the marker image (sensing.marker_render.render_marker at the true camera pose, then
sensing.marker_detect.MarkerDetector, one per run, tracking the marker from step to step as
the node does); depths exact (what the simulator's depth image holds) or from the marker's pose
(marker_pose); obstacles either the true circles within
obstacles.sensor_range (the ground-truth sensor) or the circles fitted to the scan
(sensing.scan.cast_scan from base_scan at messages.SCAN_POSE, sensing.circle_fit.fit_scan with
the obstacle_sensor.* parameters), in the robot frame.  A step whose marker is not detected is
answered with zero velocity, as the controller does on stale features.  Convergence and the
error are those of the true features (as vpc_demo's monitor); clearance: the least distance
from O_r to a true circle's edge less r_r at the sampling instants (constraint: >= d_s); fit
error: the largest distance between a fitted centre and its true circle's centre.
"""

import argparse
import os
import sys
import textwrap
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine import write_generated  # noqa: E402

from vpc_ros.core.closed_loop import joints_of, make_controller, measure_features, sense_obstacles  # noqa: E402
from vpc_ros.core.kinematics import step  # noqa: E402
from vpc_ros.core.scenario import load_scenario  # noqa: E402
from vpc_ros.tools.run import resolve_config  # noqa: E402

NOISY = ('simulator.image_noise:=5.0', 'simulator.image_blur:=3', 'simulator.scan.range_noise:=0.01')
KNOWN_RADIUS = NOISY + ('obstacle_sensor.radius_prior_std:=0.02',)    # every post has the prior's 0.3 m
WORST = 3                         # fits listed per noisy scan row
ROWS = (   # (config, features, depths, obstacles, overrides)
    ('omega07', 'discs', 'exact', 'ground_truth', ()),
    ('omega07', 'marker', 'exact', 'ground_truth', ()),
    ('omega07', 'marker', 'marker_pose', 'ground_truth', ()),
    ('omega07', 'marker', 'marker_pose', 'scan', ()),
    ('omega07', 'marker', 'marker_pose', 'scan', NOISY),
    ('omega07', 'marker', 'marker_pose', 'scan', KNOWN_RADIUS),
    ('omega09', 'discs', 'exact', 'ground_truth', ()),
    ('omega09', 'discs', 'exact', 'scan', ()),
    ('omega09', 'marker', 'marker_pose', 'scan', ()),
    ('omega09', 'marker', 'marker_pose', 'scan', NOISY),
    ('omega09', 'marker', 'marker_pose', 'scan', KNOWN_RADIUS),
    ('omega10', 'discs', 'exact', 'ground_truth', ()),
    ('omega10', 'discs', 'exact', 'scan', ()),
    ('omega10', 'marker', 'marker_pose', 'scan', ()),
    ('omega10', 'marker', 'marker_pose', 'scan', NOISY),
    ('omega10', 'marker', 'marker_pose', 'scan', KNOWN_RADIUS),
)
SCAN_POSE = (0.0, 0.0, 0.0)      # base_scan in base_link (vpc_ros.nodes.messages.SCAN_POSE)


class Sensors:
    """The front-ends of one run: measure(state) -> (features, depths or None, obstacles, fit error)."""

    def __init__(self, scenario, features, depths, obstacles):
        from vpc_ros.sensing.circle_fit import FitParams
        from vpc_ros.sensing.marker import MarkerGeometry, get_dictionary
        from vpc_ros.sensing.marker_detect import MarkerDetector
        from vpc_ros.sensing.scan import ScanGeometry

        p = scenario.params
        self.scenario, self.kind = scenario, (features, depths, obstacles)
        self.rng = np.random.default_rng(0)
        if features == 'marker':
            self.geometry = MarkerGeometry.from_points(scenario.landmark.ravel())
            self.dictionary = get_dictionary(p['landmark.marker.dictionary'])
            self.detector = MarkerDetector(p['landmark.marker.dictionary'], p['landmark.marker.id'],
                                           scenario.intrinsics)
        self.scan = ScanGeometry(**scenario.scan_fields())
        noise = max(p['obstacle_sensor.range_noise'], 0.01)
        self.fit = FitParams(radius_prior=p['obstacle_sensor.radius_prior'],
                             radius_prior_std=p['obstacle_sensor.radius_prior_std'], range_noise=noise,
                             max_rms=3.0 * noise)
        self.misses = self.dropped = 0
        self.fit_error = 0.0
        self.fits, self.steps = [], 0         # view_of_fits records, the scans so far

    def measure(self, state):
        """(features (4, 2) px or None when not detected, depths (Nv,) m, circles (K, 3) robot frame)."""
        from vpc_ros.sensing.circle_fit import fit_scan
        from vpc_ros.sensing.marker_detect import marker_pose
        from vpc_ros.sensing.marker_render import render_marker
        from vpc_ros.sensing.scan import cast_scan, compose

        sc, p = self.scenario, self.scenario.params
        features, depth = measure_features(sc, state)
        kind_f, kind_z, kind_o = self.kind
        if kind_f == 'marker':
            image = render_marker(self.geometry, self.dictionary, p['landmark.marker.id'],
                                  sc.mounting.camera_matrix(state), sc.intrinsics,
                                  noise_std=p['simulator.image_noise'], blur=p['simulator.image_blur'],
                                  rng=self.rng)
            detection = self.detector.detect(image)
            if not detection.ok:
                self.misses += 1
                features = None
            else:
                features = detection.features
                if kind_z == 'marker_pose':
                    pose = marker_pose(features, self.geometry.side, sc.intrinsics)
                    if not pose.ok:
                        self.misses += 1
                        features = None
                    depth = pose.depths
        if kind_o == 'ground_truth':
            return features, depth, sense_obstacles(sc.obstacles, sc.sensor_range, state)
        ranges = cast_scan(self.scan, SCAN_POSE, sc.obstacles, robot_pose=state[:3],
                           noise_std=p['simulator.scan.range_noise'], rng=self.rng)
        circles, dropped = fit_scan(ranges, self.scan, self.fit)
        self.dropped += len(dropped)
        self.steps += 1
        seen = np.array([[*compose(SCAN_POSE, c.centre), c.radius] for c in circles]).reshape(-1, 3)
        if len(seen):
            truth = sense_obstacles(sc.obstacles, 0.0, state)
            gaps = np.linalg.norm(seen[:, None, :2] - truth[None, :, :2], axis=-1).min(axis=1)
            self.fit_error = max(self.fit_error, float(gaps.max()))
            self.fits += view_of_fits(self.scan, circles, truth, self.steps - 1, ranges)
        return features, depth, seen


def view_of_fits(scan, circles, truth, step_index, ranges=None):
    """One record (dict) per fitted circle of a scan: its errors and how its post was seen.

    circles: fit_scan's, in the scan frame (base_scan at SCAN_POSE); truth: (K, 3) the true posts
    in the robot frame; step_index: the scan's step; ranges: its readings (count,) m.  Keys: step;
    centre_mm (to the nearest true centre), radius_mm, edge_mm (the error of the distance from the
    sensor to the post's edge), rms_mm; scan_fit_accuracy.cluster_view's post, count, span_deg,
    distance (m), ends.
    """
    from vpc_ros.sensing.scan import relative

    from scan_fit_accuracy import cluster_view, fit_errors, ray_hits

    posts = np.c_[relative(SCAN_POSE, truth[:, :2]), truth[:, 2]]
    hits = ray_hits(scan, posts)
    records = []
    for c in circles:
        view = cluster_view(scan, c.first, c.last, posts, hits, ranges)
        k = int(np.argmin(np.linalg.norm(posts[:, :2] - c.centre, axis=1)))
        centre, radius, edge = fit_errors(c, posts[k])
        records.append(dict(step=step_index, centre_mm=1e3 * centre, radius_mm=1e3 * radius,
                            edge_mm=1e3 * edge, rms_mm=1e3 * c.rms, **view))
    return records


def run(config, features, depths, obstacles, max_steps=None, overrides=(), worst=0):
    """One closed loop; returns its row of figures (dict).

    Under 'worst_fits': its ``worst`` worst fits (view_of_fits records, largest centre error first).
    """
    scenario = load_scenario(resolve_config(config), list(overrides))
    sensors = Sensors(scenario, features, depths, obstacles)
    controller = make_controller(scenario)
    desired = scenario.desired_features()
    limit = max_steps or scenario.params['run.max_steps']
    threshold = scenario.params['run.convergence_threshold']
    state = np.array(scenario.initial_state, dtype=float)
    r_r = scenario.settings.robot_radius
    clearance, converged, k = np.inf, False, 0
    start = time.perf_counter()
    for k in range(limit + 1):
        truth, _ = measure_features(scenario, state)
        error = float(np.linalg.norm(truth - desired))
        if len(scenario.obstacles):
            edge = np.linalg.norm(scenario.obstacles[:, :2] - state[:2], axis=1) - scenario.obstacles[:, 2]
            clearance = min(clearance, float(edge.min() - r_r))
        if error < threshold:
            converged = True
            break
        if k == limit:
            break
        measured, depth, seen = sensors.measure(state)
        if measured is None:
            command = np.zeros(scenario.n_inputs)          # stale features: the controller stops
        else:
            command = controller.solve(measured, depth, joints_of(scenario, *state[3:5]), seen).command
        state = step(state, command, scenario.delta_t)
    return {'config': config, 'features': features, 'depths': depths, 'obstacles': obstacles,
            'noise': ('image 5 grey, blur 3, scan 0.01 m' if overrides else 'none')
            + (f"; radius_prior_std {scenario.params['obstacle_sensor.radius_prior_std']:g} m"
               if any(o.startswith('obstacle_sensor.radius_prior_std') for o in overrides) else ''),
            'converged': converged, 'steps': k, 'final_error_px': error,
            'clearance_m': clearance if np.isfinite(clearance) else None,
            'collision': bool(np.isfinite(clearance) and clearance < 0),
            'd_s': scenario.settings.safety_distance, 'misses': sensors.misses, 'dropped': sensors.dropped,
            'fit_error_mm': sensors.fit_error * 1e3 if obstacles == 'scan' else None,
            'wall_s': time.perf_counter() - start,
            'worst_fits': sorted(sensors.fits, key=lambda f: -f['centre_mm'])[:worst]}


def table(rows):
    lines = ['| config | features | depths | obstacles | noise | converged | steps | final error px | '
             'least clearance m (d_s) | collision | detection misses | clusters dropped | '
             'fit error mm (max) | s |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        clear = '-' if r['clearance_m'] is None else f"{r['clearance_m']:.5f} ({r['d_s']:g})"
        fit = '-' if r['fit_error_mm'] is None else f"{r['fit_error_mm']:.3g}"
        lines.append(f"| {r['config']} | {r['features']} | {r['depths']} | {r['obstacles']} | "
                     f"{r['noise']} | "
                     f"{'yes' if r['converged'] else 'no'} | {r['steps']} | {r['final_error_px']:.2f} | "
                     f"{clear} | {'yes' if r['collision'] else 'no'} | {r['misses']} | {r['dropped']} | "
                     f"{fit} | {r['wall_s']:.1f} |")
    return '\n'.join(lines)


def worst_table(rows):
    """The Markdown table of the rows' worst_fits (those with any), errors in mm."""
    lines = ['| config | noise | step | centre error mm | radius error mm | near-edge error mm | readings '
             '| arc deg | distance m | arc ends |', '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        for f in r['worst_fits']:
            lines.append(f"| {r['config']} | {r['noise']} | {f['step']} | {f['centre_mm']:.1f} | "
                         f"{f['radius_mm']:.1f} | {f['edge_mm']:.1f} | {f['count']} | {f['span_deg']:.0f} | "
                         f"{f['distance']:.2f} | {' / '.join(f['ends'])} |")
    return '\n'.join(lines)


def shortarc(rows):
    """The reading of the noisy scan rows: which fits are worst, and the clearance against d_s."""
    noisy = [r for r in rows if r['worst_fits'] and 'radius_prior_std' not in r['noise']]
    told = [r for r in rows if r['worst_fits'] and 'radius_prior_std' in r['noise']]
    if not noisy:
        return ''
    fits = [f for r in noisy for f in r['worst_fits']]
    ends = sorted({e for f in fits for e in f['ends']})
    text = (f"With range noise the worst fitted centres (the table below, {WORST} per noisy row) are "
            f"posts seen on a short arc: {min(f['span_deg'] for f in fits):.0f}-"
            f"{max(f['span_deg'] for f in fits):.0f} deg of the post with "
            f"{min(f['count'] for f in fits)}-{max(f['count'] for f in fits)} readings, the arc ended "
            f"by {', '.join(ends)} (a whole post of 0.3 m shows 2 arccos(0.3 / d), 145-166 deg at "
            "1-2.5 m, as in the single-post rows of docs/scan_fit_accuracy.md); that report's "
            "\"Posts seen on a short arc\" rows give the error by arc and noise (cut side: hidden by "
            "the other post, centre: cut by the 1 m range; \"0.3 m, std 0.1\" are these posts with "
            "the default prior).  The centre and the radius err together along the line of sight, "
            "so the near edge, which the "
            f"clearance depends on, is off by less: {max(f['edge_mm'] for f in fits):.1f} mm at "
            "most in the listed fits.")
    if told:
        pairs = [(a['config'], a['fit_error_mm'], b['fit_error_mm']) for a in noisy for b in told
                 if a['config'] == b['config']]
        text += (" Telling the fit that every post has the prior's radius "
                 "(obstacle_sensor.radius_prior_std 0.02 m) changes the worst centre error "
                 + ', '.join(f'{c} {a:.1f} -> {b:.1f} mm' for c, a, b in pairs)
                 + ": a tight prior fixes the radius, not the bearing of the centre, which a cap of a few "
                 "readings leaves loose (the rows of few readings in the table below); it is no clear "
                 "gain in the loop, and the default stays 0.1 m.")
    scan_rows = [r for r in rows if r['obstacles'] == 'scan' and r['clearance_m'] is not None]
    below = [r for r in scan_rows if r['clearance_m'] < r['d_s']]
    if not below:
        return text + '  The least clearance at the sampling instants stays at or above d_s in every row.'
    deficit = max(1e3 * (r['d_s'] - r['clearance_m']) for r in below)
    names = ', '.join(f"{r['config']} ({r['noise']})" for r in below)
    return text + (f'  The least clearance at the sampling instants stays at or above d_s in every row but '
                   f'{names}: below it by {deficit:.2f} mm at most, within the near-edge error of the '
                   f"fits ({max(f['edge_mm'] for r in rows for f in r['worst_fits']):.1f} mm at most in the "
                   'table below).')


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='omega07 rows only, print, write nothing')
    parser.add_argument('--out', default=os.path.join(os.path.dirname(__file__), '..', 'docs',
                                                      'real_sensors.md'))
    args = parser.parse_args(argv)
    rows = []
    for row in ROWS:
        if args.quick and row[0] != 'omega07':
            continue
        rows.append(run(*row[:4], overrides=row[4], worst=WORST if row[4] and row[3] == 'scan' else 0))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows)
    worst = worst_table(rows)
    if args.quick:
        print(text + '\n\n' + worst)
        return 0
    reading = textwrap.fill(
        "Reading: without noise the marker's corners (sub-pixel) and PnP depths change the loop by a step "
        'at most and the fitted circles are the true ones (a noise-free near side determines the circle), '
        f'so the clearance is that of the exact loop.  {shortarc(rows)}  Clusters dropped: arcs of too '
        'few readings (a post entering the range, or its visible sliver beside the nearer post), said so '
        'on obstacle_sensor/status in the nodes.', 96)
    body = f"""{__doc__.split(chr(10) + chr(10), 2)[2].strip()}

Noise: none (the shipped configs set none), or Gaussian image noise of 5 grey levels after a
3 px blur and scan range noise of 0.01 m; the fit is told obstacle_sensor.range_noise = 0.01 m.
Rows of one config share the scene, S* and the controller; "discs / exact / ground_truth" is
vpc_run's loop.

{text}

{reading}

The same chain over DDS (`vpc_demo omega07 -p simulator.landmark_style:=marker
-p feature_extractor.detector:=aruco -p feature_extractor.depth_source:=marker_pose
-p simulator.publish_depth:=false -p obstacle_sensor.source:=scan`, or `make real-sensors` with
config/real_sensors.yaml) is checked by test/test_end_to_end.py.

The worst fits of the noisy scan rows (step: the scan's; readings, arc about the true centre,
distance of the centre, and why the arc ends at either side: benchmarks/scan_fit_accuracy.py's
cluster_view; near-edge error: of the distance from the sensor to the post's edge):

{worst}
"""
    write_generated(args.out, 'The closed loop on the real-sensor front-ends',
                    'benchmarks/real_sensors_study.py', body)
    return 0


if __name__ == '__main__':
    sys.exit(main())
