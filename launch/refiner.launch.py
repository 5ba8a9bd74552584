"""Launch the spore refiner node on a ROS 2 install: ``ros2 launch spore_ros refiner.launch.py``.

Arguments: ``params_file`` (default: the installed config/refiner.yaml), ``backend`` (spore_icp | spore | icp | init),
``registry`` (ycbv or an objects YAML), ``namespace``, ``fastdds_profile`` and the four input topics to remap
(``depth``, ``camera_info``, ``masks``, ``initial_poses``), e.g. ``depth:=/camera/depth/image_rect_raw``.

``fastdds_profile``: ``""`` (default) = the installed config/fastdds.xml unless the environment already names a
Fast DDS configuration (``FASTRTPS_DEFAULT_PROFILES_FILE``, ``FASTDDS_DEFAULT_PROFILES_FILE``,
``FASTDDS_BUILTIN_TRANSPORTS``); a path = that profile; ``none`` = Fast DDS's defaults. It is set with
SetEnvironmentVariable, i.e. for every process this launch starts: include the camera driver in the same launch
(after this one) and its large images get the shared-memory segment they need (the segment belongs to the
sending participant; docs/ros_interface.md has the measurements).
"""

import os
from pathlib import Path

from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription
from msg_bridge.contract import INPUTS  # the node's input names (installed with the package)
from spore_ros.node.startup import use_fastdds_profile  # the rule the node itself applies

PROFILE_VAR = "FASTRTPS_DEFAULT_PROFILES_FILE"  # the variable Jazzy's Fast DDS (2.14) reads


def _fastdds_environment(context):
    """The SetEnvironmentVariable actions for ``fastdds_profile`` (an OpaqueFunction: it reads the environment
    this launch was started in)."""
    choice = LaunchConfiguration("fastdds_profile").perform(context)
    if choice == "none":
        return [SetEnvironmentVariable(PROFILE_VAR, "")]  # empty: the node keeps Fast DDS's defaults
    if choice:
        return [SetEnvironmentVariable(PROFILE_VAR, choice)]
    env = dict(os.environ)
    shipped = Path(FindPackageShare("spore_ros").perform(context)) / "config" / "fastdds.xml"
    use_fastdds_profile(env, shipped)
    if env.get(PROFILE_VAR) and env.get(PROFILE_VAR) != os.environ.get(PROFILE_VAR):
        return [SetEnvironmentVariable(PROFILE_VAR, env[PROFILE_VAR])]
    return []  # the user's own configuration (or none to be had) stays


def generate_launch_description() -> LaunchDescription:
    args = [
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare("spore_ros"), "config", "refiner.yaml"]),
            description="ROS parameter file of the node",
        ),
        DeclareLaunchArgument(
            "backend", default_value="spore_icp", description="refiner.backend: spore_icp | spore | icp | init"
        ),
        DeclareLaunchArgument("registry", default_value="ycbv", description="objects.registry: ycbv | objects.yaml"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
        DeclareLaunchArgument(
            "fastdds_profile",
            default_value="",
            description="Fast DDS profile of every process of this launch: '' = the installed config/fastdds.xml "
            "unless the environment names one, a path, or 'none' (Fast DDS defaults)",
        ),
    ] + [DeclareLaunchArgument(t, default_value=t, description=f"topic of the '{t}' input") for t in INPUTS]
    node = Node(
        package="spore_ros",
        executable="refiner",
        name="spore_refiner",
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        # the file first, then the arguments: later entries override earlier ones
        parameters=[
            LaunchConfiguration("params_file"),
            {"refiner.backend": LaunchConfiguration("backend"), "objects.registry": LaunchConfiguration("registry")},
        ],
        remappings=[(t, LaunchConfiguration(t)) for t in INPUTS],
    )
    return LaunchDescription(args + [OpaqueFunction(function=_fastdds_environment), node])
