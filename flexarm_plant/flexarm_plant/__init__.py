"""flexarm_plant: the flexible arm's physics core and the ``plant`` node.

The core modules (``model``, ``equilibrium``, ``dynamics``, ``integrator``,
``case``, ``simulator``, ``actuation``, ``safety``, ``realtime``, ``supervisor``) are pure
Python + numpy/scipy with no ROS import, so they run in a notebook; ``plant_node`` is the
thin rclpy node over them (``supervisor.PlantSupervisor`` is its run-state machine).
"""
