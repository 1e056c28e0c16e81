"""The package as `ros2 run` sees it: built by `colcon build` into an install space.

The sources are copied to a fresh workspace (ws/src/vpc_ros) and built with the
colcon of this interpreter's environment (a plain build: --symlink-install runs
`setup.py develop --editable ...`, options that current setuptools rejects).  Then
the installed layout is checked (executables in lib/vpc_ros, package.xml, the
params files and the ament index marker under share/), and installed
executables are started from a shell that sourced install/setup.bash, exactly
as `ros2 run vpc_ros <name>` would start them, so that the code, the params
files and the shipped scenarios come from the install space, not the source tree.
"""

import ast
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import uuid
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = 'vpc_ros'
SOURCES = ('package.xml', 'setup.py', 'setup.cfg', 'resource', 'vpc_ros', 'config')
COLCON = Path(sys.executable).with_name('colcon')
BUILD_TIMEOUT = 120.0    # s; the build itself takes a few seconds
# Variables of an already sourced ROS / colcon environment that would leak into the workspace.
INHERITED = ('PYTHONPATH', 'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'CMAKE_PREFIX_PATH',
             'COLCON_DEFAULTS_FILE', 'COLCON_HOME', '_ROS_WHEELS_BOOTSTRAP_COMPLETE')


def console_scripts():
    """{name: 'module:function'} of the console_scripts entry points declared in setup.py."""
    tree = ast.parse((ROOT / 'setup.py').read_text(encoding='utf-8'))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'setup':
            for kw in node.keywords:
                if kw.arg == 'entry_points':
                    specs = ast.literal_eval(kw.value)['console_scripts']
                    return dict(s.replace(' ', '').split('=', 1) for s in specs)
    raise AssertionError('setup.py: no setup(entry_points=...) call')


class Workspace:
    """A colcon workspace holding a copy of the package, its environment and its build."""

    def __init__(self, root):
        self.root = root
        self.install = root / 'install'
        self.prefix = self.install / PACKAGE
        self.lib = self.prefix / 'lib' / PACKAGE
        self.share = self.prefix / 'share'
        self.domain_id = random.randrange(100, 200)
        env = {k: v for k, v in os.environ.items() if k not in INHERITED}
        env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(self.domain_id),
                   ROS_LOG_DIR=str(root / 'ros_log'), COLCON_HOME=str(root / 'colcon_home'),
                   PYTHONUNBUFFERED='1')
        self.env = env
        self.build_result = None
        self.build_seconds = None

    def copy_sources(self):
        dest = self.root / 'src' / PACKAGE
        dest.mkdir(parents=True)
        skip = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
        for name in SOURCES:
            src = ROOT / name
            if src.is_dir():
                shutil.copytree(src, dest / name, ignore=skip)
            else:
                shutil.copy2(src, dest / name)

    def build(self):
        assert COLCON.is_file(), f'{COLCON.name} is not installed next to {Path(sys.executable).name}'
        start = time.monotonic()
        self.build_result = subprocess.run(
            [str(COLCON), 'build'], cwd=self.root, env=self.env, capture_output=True, text=True,
            timeout=BUILD_TIMEOUT, stdin=subprocess.DEVNULL)
        self.build_seconds = time.monotonic() - start

    def assert_built(self):
        r = self.build_result
        assert r.returncode == 0, f'colcon build failed ({r.returncode}):\n{r.stdout}\n{r.stderr}'

    def sourced(self, *argv):
        """argv run by a bash that sourced install/setup.bash, from the workspace root."""
        return ['bash', '-c', 'source install/setup.bash && exec "$@"', 'bash', *map(str, argv)]

    def run(self, *argv, timeout=60.0):
        return subprocess.run(self.sourced(*argv), cwd=self.root, env=self.env, capture_output=True,
                              text=True, timeout=timeout, stdin=subprocess.DEVNULL)


@pytest.fixture(scope='module')
def ws(tmp_path_factory):
    """The workspace, built once for the tests of this module."""
    workspace = Workspace(tmp_path_factory.mktemp('colcon') / 'ws')
    workspace.copy_sources()
    workspace.build()
    return workspace


def test_colcon_build_succeeds(ws):
    ws.assert_built()
    assert 'Summary: 1 package finished' in ws.build_result.stdout, ws.build_result.stdout
    assert not (ws.root / 'src' / PACKAGE / '.venv').exists()


def test_install_layout_is_what_ros2_run_expects(ws):
    ws.assert_built()
    scripts = console_scripts()
    assert {'vpc_run', 'obstacle_sensor'} <= scripts.keys()          # the list is really parsed
    for name in scripts:
        exe = ws.lib / name
        assert exe.is_file() and os.access(exe, os.X_OK), f'{exe} missing or not executable'
    # the install's own metadata declares the same entry points as setup.py
    site = [p for p in (ws.prefix / 'lib').glob('python*/site-packages') if p.is_dir()]
    dists = [d for d in metadata.distributions(path=[str(p) for p in site])
             if d.metadata['Name'] == PACKAGE]
    assert len(dists) == 1, site
    installed = {ep.name: ep.value.replace(' ', '') for ep in dists[0].entry_points
                 if ep.group == 'console_scripts'}
    assert installed == scripts
    assert (ws.share / PACKAGE / 'package.xml').is_file()
    for i in range(1, 11):
        assert (ws.share / PACKAGE / 'config' / f'omega{i:02d}.yaml').is_file()
    assert (ws.share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()


def test_sourced_environment_imports_the_install_not_the_sources(ws):
    ws.assert_built()
    code = ('import vpc_ros; print(vpc_ros.__file__); '
            'from vpc_ros.tools.run import resolve_config; print(resolve_config("omega03"))')
    r = ws.run(sys.executable, '-c', code)
    assert r.returncode == 0, r.stderr
    module, config = (Path(line) for line in r.stdout.split())
    assert module.is_relative_to(ws.prefix), module
    assert config == ws.share / PACKAGE / 'config' / 'omega03.yaml'


def test_installed_obstacle_sensor_runs_and_stops_on_sigint(ws):
    """Started as `ros2 run` would; up in the graph, senses with the installed params; SIGINT -> 0."""
    ws.assert_built()
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from visualization_msgs.msg import MarkerArray

    namespace = f'/vpc_colcon_{uuid.uuid4().hex[:12]}'      # no clash with any other node
    params = ws.share / PACKAGE / 'config' / 'omega09.yaml'   # two circles, 1 m sensor range
    log = ws.root / 'obstacle_sensor.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen(
            ws.sourced(ws.lib / 'obstacle_sensor', '--ros-args', '--params-file', params,
                       '-r', f'__ns:={namespace}'),
            cwd=ws.root, env=ws.env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ws.domain_id,
               signal_handler_options=SignalHandlerOptions.NO)
    probe = rclpy.create_node(f'probe_{uuid.uuid4().hex[:12]}', namespace=namespace, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(probe)
    received = []
    probe.create_subscription(MarkerArray, f'{namespace}/obstacles', received.append, 10)
    odom = probe.create_publisher(Odometry, f'{namespace}/odom', 10)

    def spin_until(condition, what, timeout=20.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert proc.poll() is None, f'obstacle_sensor exited ({proc.returncode}):\n{log.read_text()}'
            assert time.monotonic() < deadline, f'timed out: {what}\n{log.read_text()}'
            executor.spin_once(timeout_sec=0.05)

    try:
        spin_until(lambda: ('obstacle_sensor', namespace) in probe.get_node_names_and_namespaces(),
                   'obstacle_sensor in the graph')
        spin_until(lambda: odom.get_subscription_count() > 0 and probe.count_publishers(
            f'{namespace}/obstacles') > 0, 'obstacle_sensor topics matched')
        # the robot on the first circle of the params file: the sensor must report it
        msg = Odometry()
        msg.pose.pose.position.x, msg.pose.pose.position.y = 1.5, -1.0
        msg.pose.pose.orientation.w = 1.0
        last = 0.0

        def got_markers():
            nonlocal last
            if not received and time.monotonic() - last > 0.5:
                odom.publish(msg)
                last = time.monotonic()
            return bool(received)

        spin_until(got_markers, 'obstacles from obstacle_sensor')
        assert any(m.action == m.ADD for m in received[0].markers), received[0]
        spin_until(lambda: 'in range' in log.read_text(), 'its "in range" log line', timeout=5.0)
    finally:
        executor.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown(context=context)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise AssertionError(f'obstacle_sensor ignored SIGINT for 10 s:\n{log.read_text()}') from None
    text = log.read_text()
    assert code == 0, f'exit code {code} after SIGINT:\n{text}'
    assert 'Traceback' not in text, text


def test_installed_vpc_run_finds_the_shipped_scenario(ws, tmp_path):
    ws.assert_built()
    out = tmp_path / 'omega03'
    r = ws.run(ws.lib / 'vpc_run', 'omega03', '--max-steps', '3', '--out', out, '--quiet')
    assert r.returncode == 0, f'vpc_run exited {r.returncode}:\n{r.stdout}\n{r.stderr}'
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['steps'] <= 3, summary
    assert 'Traceback' not in r.stderr, r.stderr
