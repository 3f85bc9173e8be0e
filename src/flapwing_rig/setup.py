from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'flapwing_rig'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['py.typed']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml')),
        (f'share/{PACKAGE}/live', glob('share/live/*')),
        (f'share/{PACKAGE}/launch', glob('launch/*.launch.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flapwing developers',
    maintainer_email='flapwing@example.org',
    description='Rig protocol and drivers, lifecycle rig node, bag recorder/player/tools.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            f'rig = {PACKAGE}.nodes.rig:main',
            f'recorder = {PACKAGE}.nodes.recorder:main',
            f'player = {PACKAGE}.nodes.player:main',
            f'virtual_rig = {PACKAGE}.tools.virtual_rig:main',
            f'freq_sweep = {PACKAGE}.tools.freq_sweep:main',
            f'bag_info = {PACKAGE}.tools.bag_info:main',
            f'recover = {PACKAGE}.tools.recover:main',
            f'bench = {PACKAGE}.tools.bench:main',
            f'echo = {PACKAGE}.tools.echo:main',
            f'emulated_mcu = {PACKAGE}.tools.emulated_mcu:main',
            f'live = {PACKAGE}.nodes.live:main',
            f'flapwing_ros2 = {PACKAGE}.cli:main',
            f'calibrate = {PACKAGE}.tools.calibrate:main',
        ],
    },
)
