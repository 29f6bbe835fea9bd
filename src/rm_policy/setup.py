"""ament_python / pip package rm_policy."""

from setuptools import find_packages, setup

package_name = "rm_policy"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    include_package_data=True,
    package_data={package_name: ["**/*.json", "**/*.safetensors", "**/*.yaml", "**/*.xml", "**/*.c"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="Relational Mimic maintainers",
    maintainer_email="maintainers@relational-mimic.invalid",
    description="Policy node: stacks k frames per environment and serves the (Non-)Local agent of Relational Mimic.",
    license="MIT",
    entry_points={
        "console_scripts": [
            "rm_policy = rm_policy.node:main",
            "rm_deploy = rm_policy.deploy:main",
        ],
    },
)
