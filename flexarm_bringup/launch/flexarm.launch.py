"""The node graph for ROS 2 users: the plant and the observer, as ``flexarm run`` starts them.

    ros2 launch flexarm_bringup flexarm.launch.py case:=fig8 sample_period:=0.004 mode:=realtime

Arguments: ``case`` (fig6 .. fig12), ``sample_period`` (s; empty: the case's), ``mode``
(``realtime`` | ``lockstep``), ``duration`` (plant time after which the plant holds; 0: run
until stopped), ``actuation_delay`` (realtime; empty: the runner's 0.012 s), ``params_file``
(default: the case file in this package's share). Each node
gets the case file and then the run's overrides from
:meth:`flexarm_bringup.graph.GraphConfig.node_overrides`, the same ones the runner writes, so
the two start the same graph. (The runner also waits for its own listener and stops the
nodes; here, stop with Ctrl-C.)
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from flexarm_bringup.graph import GraphConfig
from launch import LaunchDescription


def _nodes(context):
    case = LaunchConfiguration("case").perform(context)
    mode = LaunchConfiguration("mode").perform(context)
    sample_period = LaunchConfiguration("sample_period").perform(context).strip()
    duration = float(LaunchConfiguration("duration").perform(context) or 0.0)
    delay = LaunchConfiguration("actuation_delay").perform(context).strip()
    params_file = LaunchConfiguration("params_file").perform(context).strip() or os.path.join(
        get_package_share_directory("flexarm_bringup"), "config", f"{case}.yaml")
    config = GraphConfig(case=case, mode=mode,
                         sample_period=float(sample_period) if sample_period else None,
                         duration=duration if duration > 0 else None)
    if delay:
        config.actuation_delay = float(delay)
    overrides = config.node_overrides()
    return [
        Node(package="flexarm_plant", executable="plant", name="plant", output="screen",
             parameters=[params_file, overrides["plant"]]),
        Node(package="flexarm_observer", executable="observer", name="observer", output="screen",
             parameters=[params_file, overrides["observer"]]),
    ]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("case", default_value="fig8", description="fig6 .. fig12"),
        DeclareLaunchArgument("sample_period", default_value="",
                              description="observer sample period (s); empty: the case's"),
        DeclareLaunchArgument("mode", default_value="realtime", choices=["realtime", "lockstep"],
                              description="timing mode of both nodes"),
        DeclareLaunchArgument("duration", default_value="0",
                              description="plant time (s) after which the plant holds; 0: never"),
        DeclareLaunchArgument("actuation_delay", default_value="",
                              description="realtime: plant actuation delay (s), modelled by "
                                          "the observer; empty: 0.012"),
        DeclareLaunchArgument("params_file", default_value="",
                              description="case parameter file "
                                          "(default: share/config/<case>.yaml)"),
        OpaqueFunction(function=_nodes),
    ])
