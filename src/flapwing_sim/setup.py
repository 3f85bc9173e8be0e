from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'flapwing_sim'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['py.typed']},
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml') + glob('config/*.xml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='flapwing developers',
    maintainer_email='flapwing@example.org',
    description='Aeroelastic flapping-wing model, simulator and estimator nodes, offline tools.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            f'model = {PACKAGE}.tools.model_cli:main',
            f'simulator = {PACKAGE}.nodes.simulator:main',
            f'estimator = {PACKAGE}.nodes.estimator:main',
            f'validate = {PACKAGE}.tools.validate:main',
            f'sweep = {PACKAGE}.tools.sweep:main',
            f'schedule = {PACKAGE}.tools.schedule:main',
            f'schedule_eval = {PACKAGE}.tools.schedule_eval:main',
            f'morphing = {PACKAGE}.nodes.morphing:main',
        ],
    },
)
