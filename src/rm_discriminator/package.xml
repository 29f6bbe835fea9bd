<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>rm_discriminator</name>
  <version>0.1.0</version>
  <description>Discriminator/learner node: builds rollouts, computes surrogate rewards -log(1-D) and trains with PPO (Relational Mimic, Algorithm 1).</description>
  <maintainer email="maintainers@relational-mimic.invalid">Relational Mimic maintainers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rm_msgs_py</exec_depend>
  <exec_depend>rm_sim</exec_depend>
  <exec_depend>rm_policy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
