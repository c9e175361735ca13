"""ament_python package mm_estimator (also installable with pip install -e .)."""
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

package_name = 'mm_estimator'
here = Path(__file__).parent
# The one place with pinned versions is requirements.txt; the ROS packages come from the ROS install
# under colcon, so only the pure-Python libraries are declared here (test and development tools excluded,
# plotting and the batch runs' Dask and pyarrow in the extra 'offline': the node and replay need none
# of them; a command that does says which extra to install).  tqdm (replay's progress bar) is small and
# a hard dependency.
requirements = [
    line.split('#')[0].strip() for line in (here / 'requirements.txt').read_text().splitlines()
]
DEVELOPMENT = ('ros-jazzy', 'pytest', 'colcon', 'ruff', 'mypy', 'types-', 'import-linter')
OFFLINE = ('matplotlib', 'dask', 'distributed', 'pyarrow')
install_requires = [
    r for r in requirements if r and not r.startswith(DEVELOPMENT) and not r.startswith(OFFLINE)
]
extras_require = {'offline': [r for r in requirements if r.startswith(OFFLINE)]}

data_files = [
    ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
    ('share/' + package_name, ['package.xml']),
    ('share/' + package_name + '/config', sorted(glob('config/*.yaml'))),
]
if glob('launch/*.py'):
    data_files.append(('share/' + package_name + '/launch', sorted(glob('launch/*.py'))))

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    # the packages live at the project root: an editable install (pip install -e .) is then a plain .pth
    # entry, and setuptools shows no "Editable installation" warning box about shadowing folders
    package_dir={'': '.'},
    data_files=data_files,
    install_requires=install_requires,
    extras_require=extras_require,
    zip_safe=True,
    maintainer='mm_estimator developers',
    maintainer_email='mm_estimator@example.com',
    description='Multi-model state estimator for ROS 2 with model probabilities and validation',
    license='Apache-2.0',
    python_requires='>=3.10',
    entry_points={
        'console_scripts': [
            'mm-estimator = mm_estimator.cli.main:main',
            'mm_estimator_node = mm_estimator.cli.node:main',
            'mm_estimator_warmup = mm_estimator.warmup:main',
        ],
    },
)
