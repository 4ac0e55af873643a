# Both an ament_python package (colcon build) and a plain pip-installable package.
from setuptools import find_packages, setup

PACKAGE = "analysis"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["cases/*.yaml", "scenarios/*.yaml", "campaigns/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
    ],
    install_requires=["numpy", "scipy", "matplotlib", "microgrid_graph", "controllers", "sim_plant"],
    python_requires=">=3.11",
    entry_points={"console_scripts": ["mgncs = analysis.cli:main"]},
)
