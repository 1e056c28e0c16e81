"""Search for Table 1's set B: scenes where the occultation constraint has something to prevent.

    python benchmarks/occultation_scene_search.py [--candidates N] [--seed S] [--jobs J]
                                                  [--max-steps K] [--out FILE.json]

Omega_5 (no occultation constraint) and Omega_6 (the constraint on) share one scene and one
margin.  The mechanism (issue 21): a goal close to the landmark, so that S* lies a few px
inside the tightened boundary S_min/S_max, approached from a start far off to the side; the
unconstrained VPC sees the landmark obliquely at close range on its way and the near-side
points grow beyond the boundary.  Each candidate draws the goal distance to the landmark,
the room between S* and the boundary (which sets vpc.occultation_constraint.margin), a start
to the side with the camera turned toward the landmark, and one obstacle between them; it
runs config/omega05.yaml with those overrides, with the constraint off and on, and records
each summary.  A candidate qualifies when both converge with the safety distance kept, the
features cross the boundary by at least --excess px (default 20) without the constraint and
stay inside it with the constraint.  Prints one line per candidate and the qualifying ones,
best first (largest excess, then fewest steps with the constraint); --out keeps them all as
JSON (the overrides reproduce a scene with vpc_run).
"""

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.tools.run import run_summary

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'omega05.yaml'
LANDMARK_X = 5.0            # m, the landmark's plane (config/omega05.yaml)
HALF_SIDE = 0.2             # m, half the landmark's side: S*'s |X| is f * HALF_SIDE / distance
FOCAL, HALF_HEIGHT = 400.0, 240.0   # px: S_max(X) = HALF_HEIGHT - margin


def fmt(values):
    return '[' + ','.join(f'{v:.3f}' for v in values) + ']'


def draw(rng):
    """One candidate scene as parameter overrides (name:=value) of config/omega05.yaml."""
    distance = rng.uniform(0.5, 0.75)                  # m, goal camera to the landmark's plane
    room = rng.uniform(8.0, 20.0)                      # px between S* and the tightened boundary
    margin = round(HALF_HEIGHT - FOCAL * HALF_SIDE / distance - room, 1)
    side = rng.choice((-1.0, 1.0))
    x = rng.uniform(0.5, 3.5)
    y = side * rng.uniform(1.2, 3.0)
    theta_r = rng.uniform(-0.4, 0.6) * -side
    bearing = np.arctan2(0.0 - y, LANDMARK_X - x)       # toward the landmark's centre
    theta_p = bearing - theta_r + rng.uniform(-0.1, 0.1)
    goal = (LANDMARK_X - distance, 0.0, 0.0)
    t = rng.uniform(0.3, 0.7)                          # the obstacle part of the way, off the line
    centre = np.array((x, y)) + t * (np.array(goal[:2]) - (x, y))
    centre += rng.uniform(-0.4, 0.4, 2)
    radius = rng.uniform(0.15, 0.3)
    overrides = [f'robot.initial_pose:={fmt((x, y, theta_r, theta_p))}', f'goal.camera_pose:={fmt(goal)}',
                 f'obstacles.circles:={fmt((*centre, radius))}',
                 f'vpc.occultation_constraint.margin:={margin:.1f}']
    return overrides


def outcome(summary):
    keys = ('converged', 'steps', 'final_feature_error_px', 'features_in_image_always',
            'features_in_tightened_boundary_always', 'max_tightened_boundary_excess_px',
            'min_obstacle_clearance_m', 'last_status')
    return {k: summary[k] for k in keys}


def evaluate(args):
    """(index, overrides, {'omega05': outcome, 'omega06': outcome}), or {'error': why} when refused."""
    index, overrides, max_steps = args
    result = {}
    for name, enabled in (('omega05', 'false'), ('omega06', 'true')):
        try:
            scenario = load_scenario(CONFIG, overrides + [f'vpc.occultation_constraint.enabled:={enabled}'])
        except ConfigError as exc:         # a drawn scene the schema refuses (e.g. landmark not in view)
            return index, overrides, {'error': str(exc).splitlines()[0]}
        result[name] = outcome(run_summary(run_closed_loop(scenario, max_steps=max_steps)))
    return index, overrides, result


def qualifies(result, excess, clearance=0.1 - 1e-6):
    if 'error' in result:
        return False
    a, b = result['omega05'], result['omega06']
    return (a['converged'] and b['converged'] and a['max_tightened_boundary_excess_px'] >= excess
            and b['features_in_tightened_boundary_always']
            and all(r['min_obstacle_clearance_m'] is not None and r['min_obstacle_clearance_m'] >= clearance
                    for r in (a, b)))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--candidates', type=int, default=40)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--jobs', type=int, default=1)
    parser.add_argument('--max-steps', type=int, default=250)
    parser.add_argument('--excess', type=float, default=20.0, help='px beyond the boundary without it')
    parser.add_argument('--out', help='JSON file for every candidate')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    rng = np.random.default_rng(args.seed)
    tasks = [(i, draw(rng), args.max_steps) for i in range(args.candidates)]
    records = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for index, overrides, result in pool.map(evaluate, tasks):
            records.append({'index': index, 'overrides': overrides, 'result': result,
                            'qualifies': qualifies(result, args.excess)})
            if 'error' in result:
                print(f'{index:3d} invalid: {result["error"]}', flush=True)
                continue
            a, b = result['omega05'], result['omega06']
            print(f'{index:3d} off: {"conv" if a["converged"] else "FAIL"} {a["steps"]:3d} steps, '
                  f'excess {a["max_tightened_boundary_excess_px"]:6.1f} px | on: '
                  f'{"conv" if b["converged"] else "FAIL"} {b["steps"]:3d} steps, excess '
                  f'{b["max_tightened_boundary_excess_px"]:5.2f} px | {" ".join(overrides)}', flush=True)
    good = sorted((r for r in records if r['qualifies']),
                  key=lambda r: (-r['result']['omega05']['max_tightened_boundary_excess_px'],
                                 r['result']['omega06']['steps']))
    print(f'{len(good)} of {len(records)} candidates qualify (seed {args.seed})')
    for r in good:
        off, on = r['result']['omega05'], r['result']['omega06']
        print(f'  {r["index"]:3d}: excess {off["max_tightened_boundary_excess_px"]:.1f} px, '
              f'steps {off["steps"]} / {on["steps"]}: {" ".join(r["overrides"])}')
    if args.out:
        Path(args.out).write_text(json.dumps(records, indent=1), encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
