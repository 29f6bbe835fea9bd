"""ament_python / pip package rm_sim."""

from setuptools import find_packages, setup

package_name = "rm_sim"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    include_package_data=True,
    package_data={package_name: ["**/*.json", "**/*.safetensors", "**/*.yaml", "**/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="Relational Mimic maintainers",
    maintainer_email="maintainers@relational-mimic.invalid",
    description="MuJoCo simulator node: steps Hopper/Walker2d/InvertedPendulum/Reacher on action topics and publishes rendered 84x84 frames.",
    license="MIT",
    entry_points={
        "console_scripts": ["rm_sim = rm_sim.node:main"],
    },
)
