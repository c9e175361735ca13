<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mm_estimator</name>
  <version>0.1.0</version>
  <description>Multi-model state estimator: a bank of Kalman filters with Bayesian model probabilities (static, floored, IMM), fused state and covariance, residual whiteness validation and parameter estimation.</description>
  <maintainer email="mm_estimator@example.com">mm_estimator developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <!-- /tf (output.publish_tf); without it the node warns once and publishes no TF -->
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- Python libraries pinned in requirements.txt; where rosdep has no key for one, pip installs it
       (pip install -r requirements.txt) -->
  <exec_depend>python3-filterpy</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>python3-zstandard</exec_depend>
  <exec_depend>python3-pymap3d</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <!-- offline commands only (validate's figures, replay's progress bar): setup.py's extra "offline" -->
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-mcap</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
