"""Launch the spore refiner node on a ROS 2 install: ``ros2 launch spore_ros refiner.launch.py``.

Arguments: ``params_file`` (default: the installed config/refiner.yaml), ``backend`` (spore_icp | spore | icp | init),
``registry`` (ycbv or an objects YAML), ``namespace``, ``fastdds_profile``, ``managed`` and the input topics to
remap (``depth``, ``camera_info``, ``masks``, ``initial_poses``, ``detections``), e.g.
``depth:=/camera/depth/image_rect_raw``.

``managed``: ``false`` (default) = the ``refiner`` node, refining from its start; ``true`` = the managed
``refiner_lifecycle`` (a launch_ros LifecycleNode, unconfigured until a launch event or ``ros2 lifecycle set``
configures and activates it).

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
from launch_ros.actions import LifecycleNode, Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription
from msg_bridge.contract import INPUTS, OBJECT_INPUTS  # the node's input names (installed with the package)
from spore_ros.node.startup import use_fastdds_profile  # the rule the node itself applies

PROFILE_VAR = "FASTRTPS_DEFAULT_PROFILES_FILE"  # the variable Jazzy's Fast DDS (2.14) reads
#: every input topic a remap argument names: the four inputs and the other objects input
TOPICS = tuple(dict.fromkeys((*INPUTS, *OBJECT_INPUTS)))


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
        DeclareLaunchArgument(
            "managed",
            default_value="false",
            description="true: the managed refiner_lifecycle node (unconfigured until configured and activated)",
        ),
    ] + [DeclareLaunchArgument(t, default_value=t, description=f"topic of the '{t}' input") for t in TOPICS]
    return LaunchDescription(
        args + [OpaqueFunction(function=_fastdds_environment), OpaqueFunction(function=_refiner_node)]
    )


def _refiner_node(context):
    """The node action: ``refiner`` as a launch_ros Node, or with ``managed:=true`` ``refiner_lifecycle`` as a
    LifecycleNode (an OpaqueFunction: it reads the argument)."""
    managed = LaunchConfiguration("managed").perform(context).lower() in ("true", "1", "yes")
    kind, executable = (LifecycleNode, "refiner_lifecycle") if managed else (Node, "refiner")
    return [
        kind(
            package="spore_ros",
            executable=executable,
            name="spore_refiner",
            namespace=LaunchConfiguration("namespace"),
            output="screen",
            # the file first, then the arguments: later entries override earlier ones
            parameters=[
                LaunchConfiguration("params_file"),
                {
                    "refiner.backend": LaunchConfiguration("backend"),
                    "objects.registry": LaunchConfiguration("registry"),
                },
            ],
            remappings=[(t, LaunchConfiguration(t)) for t in TOPICS],
        )
    ]
