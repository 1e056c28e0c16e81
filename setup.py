"""Setuptools entry for the vpc_ros ROS 2 (ament_python) package."""

from glob import glob
import os

from setuptools import find_packages, setup

package_name = 'vpc_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages',
            ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'),
            glob(os.path.join('config', '*.yaml')) + glob(os.path.join('config', '*.xml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='vpc_ros maintainers',
    maintainer_email='maintainers@vpc-ros.invalid',
    description=(
        'Visual Predictive Control for a differential-drive robot with a '
        'pan camera (Durand-Petiteville & Cadenat)'),
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'simulator = vpc_ros.nodes.simulator:main',
            'feature_extractor = vpc_ros.nodes.feature_extractor:main',
            'obstacle_sensor = vpc_ros.nodes.obstacle_sensor:main',
            'vpc_controller = vpc_ros.nodes.vpc_controller:main',
            'fault_injector = vpc_ros.nodes.fault_injector:main',
            'vpc_demo = vpc_ros.tools.demo:main',
            'vpc_echo = vpc_ros.tools.echo:main',
            'vpc_plot = vpc_ros.tools.plot_bag:main',
            'vpc_run = vpc_ros.tools.run:main',
            'vpc_table1 = vpc_ros.tools.table1:main',
        ],
    },
)
