"""Launch the mm_estimator node with an installed parameters file (needs launch_ros: a full ROS 2 install).

    ros2 launch mm_estimator mm_estimator.launch.py                       # config/maneuver.yaml
    ros2 launch mm_estimator mm_estimator.launch.py config:=two_sensors.yaml
    ros2 launch mm_estimator mm_estimator.launch.py params_file:=/path/to/my.yaml use_sim_time:=true

``config`` names a file in the package's installed ``share/mm_estimator/config``; ``params_file``
(an absolute path) overrides it.
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

DEFAULT_CONFIG = 'maneuver.yaml'


def generate_launch_description() -> LaunchDescription:
    installed = PathJoinSubstitution(
        [FindPackageShare('mm_estimator'), 'config', LaunchConfiguration('config')]
    )
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                'config',
                default_value=DEFAULT_CONFIG,
                description='parameters file in share/mm_estimator/config',
            ),
            DeclareLaunchArgument(
                'params_file',
                default_value=installed,
                description='parameters file (absolute path); default: the installed config',
            ),
            DeclareLaunchArgument(
                'use_sim_time',
                default_value='false',
                description='use /clock (e.g. from mm-estimator play --clock)',
            ),
            Node(
                package='mm_estimator',
                executable='mm_estimator_node',
                name='mm_estimator',
                output='screen',
                emulate_tty=True,
                parameters=[
                    LaunchConfiguration('params_file'),
                    {'use_sim_time': LaunchConfiguration('use_sim_time')},
                ],
            ),
        ]
    )
