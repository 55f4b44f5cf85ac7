"""piezoworm_ros: ROS 2 driver, controller and bench for an inchworm piezo XY stage."""

__version__ = '0.1.0'  # keep equal to package.xml and setup.py (test/test_packaging.py checks)
