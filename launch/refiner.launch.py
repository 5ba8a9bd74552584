"""Launch the spore refiner node on a ROS 2 install: ``ros2 launch spore_ros refiner.launch.py``.

Arguments: ``params_file`` (default: the installed config/refiner.yaml), ``backend`` (spore_icp | spore | icp | init),
``registry`` (ycbv or an objects YAML), ``namespace``, and the four input topics to remap (``depth``,
``camera_info``, ``masks``, ``initial_poses``), e.g. ``depth:=/camera/depth/image_rect_raw``.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from msg_bridge.contract import INPUTS  # the node's input names (installed with the package)


def generate_launch_description() -> LaunchDescription:
    args = [
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare("spore_ros"), "config", "refiner.yaml"]),
            description="ROS parameter file of the node",
        ),
        DeclareLaunchArgument("backend", default_value="spore_icp", description="refiner.backend: spore_icp | spore | icp | init"),
        DeclareLaunchArgument("registry", default_value="ycbv", description="objects.registry: ycbv | objects.yaml"),
        DeclareLaunchArgument("namespace", default_value="", description="node namespace"),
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
    return LaunchDescription(args + [node])
