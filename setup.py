# Used twice: by catkin (catkin_python_setup: the Python package in the devel space, for the ROS
# nodes) and by pip (`pip install -e .` in the venv: the `softtrack` command line).
from setuptools import find_packages, setup

from catkin_pkg.python_setup import generate_distutils_setup

setup(**generate_distutils_setup(
    packages=find_packages("src"),
    package_dir={"": "src"},
    entry_points={"console_scripts": ["softtrack = softtrack.cli:main"]},
))
