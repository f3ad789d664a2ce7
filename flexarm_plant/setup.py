from setuptools import find_packages, setup

package_name = 'flexarm_plant'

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
    description='Simulated flexible two-joint robot arm (plant node and physics model).',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'plant = flexarm_plant.plant_node:main',
        ],
    },
)
