"""Two mm_estimator instances for nav2, as robot_localization's dual_ekf_navsat example (needs launch_ros:
a full ROS 2 install).

    ros2 launch mm_estimator dual.launch.py
    ros2 launch mm_estimator dual.launch.py use_sim_time:=true        # with mm-estimator play --clock
    ros2 launch mm_estimator dual.launch.py local_params:=/path/local.yaml global_params:=/path/global.yaml

* ``local`` (config/ugv_local.yaml: wheel odometry + IMU, world frame odom): TF odom -> base_link and
  /odometry/local at 50 Hz, for nav2's controller and local costmap.
* ``global`` (config/ugv_global.yaml: + GNSS, world frame map): TF map -> odom, from odom -> base_link on
  /tf, and /odometry/global, for the global costmap and planner.

Each runs in its own namespace (``/local``, ``/global``): its set_pose topic is ``/local/set_pose`` and
``/global/set_pose``, its services ``/local/mm_estimator/reset`` and so on.  The parameters files use the
``/**`` key, so they apply whatever the namespace.
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription


def instance(name: str) -> Node:
    return Node(
        package='mm_estimator',
        executable='mm_estimator_node',
        name='mm_estimator',
        namespace=name,
        output='screen',
        emulate_tty=True,
        parameters=[
            LaunchConfiguration(f'{name}_params'),
            {'use_sim_time': LaunchConfiguration('use_sim_time')},
        ],
    )


def generate_launch_description() -> LaunchDescription:
    config = PathJoinSubstitution([FindPackageShare('mm_estimator'), 'config'])
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                'local_params',
                default_value=PathJoinSubstitution([config, 'ugv_local.yaml']),
                description='parameters of the local instance (world frame odom)',
            ),
            DeclareLaunchArgument(
                'global_params',
                default_value=PathJoinSubstitution([config, 'ugv_global.yaml']),
                description='parameters of the global instance (world frame map)',
            ),
            DeclareLaunchArgument(
                'use_sim_time',
                default_value='false',
                description='use /clock (e.g. from mm-estimator play --clock)',
            ),
            instance('local'),
            instance('global'),
        ]
    )
