import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'flexarm_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        (os.path.join('share', package_name, 'config'), glob('config/*.yaml')),
        (os.path.join('share', package_name, 'config', 'sros2'), glob('config/sros2/*.xml')),
        (os.path.join('share', package_name, 'launch'), glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flexarm',
    maintainer_email='flexarm@example.com',
    description='Command line tool, recorder, launch files and configurations for flexarm.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'flexarm = flexarm_bringup.cli:main',
            'recorder = flexarm_bringup.recorder:main',
            'link = flexarm_bringup.link:main',
            'foxglove_bridge = flexarm_bringup.foxglove_bridge:main',
        ],
    },
)
