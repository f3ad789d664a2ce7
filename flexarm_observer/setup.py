from setuptools import find_packages, setup

package_name = 'flexarm_observer'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flexarm',
    maintainer_email='flexarm@example.com',
    description='Observer and controller node for the flexible robot arm.',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'observer = flexarm_observer.observer_node:main',
        ],
    },
)
