from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'piezoworm_ros'
VERSION = '0.1.0'  # keep equal to package.xml <version> (test/test_packaging.py checks)

# os.path.exists: skip dangling links that colcon --symlink-install leaves in
# build/ after a config file is deleted.
setup(
    name=PACKAGE,
    version=VERSION,
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        # the parameters and the Fast DDS profiles (piezoworm_ros/ros/network.py)
        (os.path.join('share', PACKAGE, 'config'),
         [f for f in sorted(glob('config/*.yaml') + glob('config/fastdds_*.xml'))
          if os.path.exists(f)]),
        (os.path.join('share', PACKAGE, 'launch'),
         [f for f in glob('launch/*.launch.xml') if os.path.exists(f)]),
    ],
    install_requires=['setuptools'],
    # piezoworm_ros.bluesky: ophyd-async devices and plans (pinned set: requirements-bluesky.txt)
    extras_require={'bluesky': ['bluesky>=1.15,<1.16', 'ophyd-async>=0.21,<0.22']},
    zip_safe=True,
    maintainer='piezoworm_ros developers',
    maintainer_email='dev@piezoworm.invalid',
    description='ROS 2 driver, controller and bench for an inchworm piezo XY stage.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'axis_node = piezoworm_ros.nodes.axis_node:main',
            'stage_node = piezoworm_ros.nodes.stage_node:main',
            'piezoworm_bench = piezoworm_ros.lab.bench:main',
            'piezoworm = piezoworm_ros.lab.cli:main',
            'piezoworm_device_emulator = piezoworm_ros.emulator.cli:main',
        ],
        # the backend registry (piezoworm_ros.core.backends.base.load_backend): name = module:class
        'piezoworm_ros.backends': [
            'sim = piezoworm_ros.core.backends.sim:SimulatedBackend',
            'device = piezoworm_ros.core.backends.device:DeviceBackend',
        ],
    },
)
