"""ament_python package spore_ros: the SporeAgent refiner (spore_core), the ROS message bridge and the node."""

from glob import glob

from setuptools import find_packages, setup

package_name = "spore_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["spore_core*", "msg_bridge*", "spore_ros*"]),
    package_data={
        "spore_core.agent": ["weights/*.safetensors", "weights/*.json"],
        # the vision_msgs / tf2_msgs definitions (rosbags typestores and the venv's message build read them)
        "msg_bridge.interfaces": ["*/msg/*.msg"],
    },
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.xml")),
        ("share/" + package_name + "/config/meshes", glob("config/meshes/*")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("share/" + package_name + "/bags", glob("bags/*.mcap")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="spore developers",
    maintainer_email="spore@example.com",
    description="Scene-level plausible multi-object 6D pose refinement (SporeAgent) as a ROS 2 node",
    license="MIT",
    entry_points={
        "console_scripts": [
            "refiner = spore_ros.node.refiner:main",
            "refiner_lifecycle = spore_ros.node.lifecycle:main",
            "spore = spore_ros.tools.cli:main",
        ],
    },
)
