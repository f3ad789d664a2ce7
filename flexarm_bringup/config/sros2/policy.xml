<?xml version="1.0" encoding="UTF-8"?>
<!--
  SROS2 access-control policy of the flexarm graph (ROS 2 distributions whose Fast DDS or
  Cyclone DDS has the DDS Security plugins; the PyPI wheels have none, see docs/network.md).

  Only the observer publishes joint_command (or the link relay, when the observer sits behind
  it on link/joint_command); only the plant publishes tip_measurement, plant_state and actuation;
  only the runner may call the plant's start, rearm and reset services. Each node gets an enclave:

    ros2 security create_keystore keys
    for e in plant observer link recorder runner; do
      ros2 security create_enclave keys /flexarm/$e
      ros2 security create_permission keys /flexarm/$e flexarm_bringup/config/sros2/policy.xml
    done
    export ROS_SECURITY_KEYSTORE=$PWD/keys ROS_SECURITY_ENABLE=true ROS_SECURITY_STRATEGY=Enforce
    then start each node with its enclave (the ROS argument "enclave", e.g. /flexarm/plant)

  Every node also needs rcl's own topics and services (rosout, parameter_events, the parameter
  and type-description services): they are listed in each profile, so this file stands alone.
-->
<policy version="0.2.0">
  <enclaves>
    <enclave path="/flexarm/plant">
      <profiles>
        <profile ns="/" node="plant">
          <topics publish="ALLOW">
            <topic>tip_measurement</topic>
            <topic>plant_state</topic>
            <topic>actuation</topic>
            <topic>joint_states</topic>
            <topic>tip_point</topic>
            <topic>arm_markers</topic>
            <topic>clock</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>joint_command</topic>
            <topic>observer_ready</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/start</service>
            <service>~/rearm</service>
            <service>~/reset</service>
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/flexarm/observer">
      <profiles>
        <profile ns="/" node="observer">
          <topics publish="ALLOW">
            <topic>joint_command</topic>
            <topic>link/joint_command</topic>
            <topic>observer_ready</topic>
            <topic>observer_state</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>tip_measurement</topic>
            <topic>link/tip_measurement</topic>
            <topic>plant_state</topic>
            <topic>clock</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/reset</service>
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/flexarm/link">
      <profiles>
        <profile ns="/" node="link">
          <topics publish="ALLOW">
            <topic>link/tip_measurement</topic>
            <topic>joint_command</topic>
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>tip_measurement</topic>
            <topic>link/joint_command</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/flexarm/recorder">
      <profiles>
        <profile ns="/" node="recorder">
          <topics subscribe="ALLOW">
            <topic>tip_measurement</topic>
            <topic>link/tip_measurement</topic>
            <topic>joint_command</topic>
            <topic>link/joint_command</topic>
            <topic>plant_state</topic>
            <topic>observer_state</topic>
            <topic>observer_ready</topic>
            <topic>actuation</topic>
            <topic>joint_states</topic>
            <topic>tip_point</topic>
            <topic>arm_markers</topic>
            <topic>clock</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <services reply="ALLOW">
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/get_type_description</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/flexarm/runner">
      <profiles>
        <profile ns="/" node="flexarm_run_monitor">
          <topics subscribe="ALLOW">
            <topic>tip_measurement</topic>
            <topic>joint_command</topic>
            <topic>plant_state</topic>
            <topic>observer_state</topic>
            <topic>observer_ready</topic>
            <topic>actuation</topic>
            <topic>clock</topic>
            <topic>parameter_events</topic>
          </topics>
          <topics publish="ALLOW">
            <topic>rosout</topic>
            <topic>parameter_events</topic>
          </topics>
          <services request="ALLOW">
            <service>/plant/start</service>
            <service>/plant/rearm</service>
            <service>/plant/reset</service>
            <service>/observer/reset</service>
          </services>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
