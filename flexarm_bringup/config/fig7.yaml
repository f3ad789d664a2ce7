# Fig 7: l = 120 in, r^t = 130 in; paper phi^f = 42.3 deg, R = 5.7, t_s = 4.2 s
# Lee, Haynes, Wang, Tsai (NBS), "Control of Flexible Robot Arm". Paper units at this
# edge (in, deg, lbf); the nodes and the library work in SI.
# Use: ros2 run flexarm_plant plant --ros-args --params-file fig7.yaml
#      ros2 run flexarm_observer observer --ros-args --params-file fig7.yaml
/**:
  ros__parameters:
    case: fig7
    # arm: hollow aluminium tube, payload at the tip (shared by plant and observer)
    length_in: 120.0
    outer_radius_in: 1.0
    inner_radius_in: 0.9
    youngs_modulus_pa: 6.895e+10
    density_kg_m3: 2713.0
    tip_payload_lbf: 40.0
    gravity_m_s2: 9.81
    plant_elements: 12
    # target tip position, spherical (r^t, theta^t, phi^t)
    target_radius_in: 130.0
    target_theta_deg: 45.0
    target_phi_deg: 45.0
    # initial state: theta(0), phi(0); 'deflected' = at rest in static equilibrium
    initial_theta_deg: 0.0
    initial_phi_deg: 90.0
    initial_deflection: deflected
/**/plant:
  ros__parameters:
    # beta of eq (92): the paper's steel value, so a long run stays put (undamped the loop is
    # only marginally stable); flexarm reproduce runs the paper's figures at beta = 0
    damping_ratio: 0.002
/**/observer:
  ros__parameters:
    observer_elements: 4
    coarse_gains: [40.0, 40.0]  # c (1/s^2), d (1/s) of eqs (68)-(69), both channels
    control_shift: 25.0  # lambda_0 (1/s), eq (73)
    observer_shift: 26.25  # gamma_0 (1/s), eq (74)
    control_decay: 4.0  # xi, eq (75)
    observer_decay: 4.0  # zeta, eq (76)
    switch_threshold_deg: 5.0  # theta^e = phi^e, eq (70)
    estimator_nonlinear_coarse: true  # keep N-hat in eq (67) during coarse control
    sample_period: 0.001  # s; the paper's sampled runs: Fig 11 10 ms, Fig 12 4 ms
    unified: true  # paper: plant and observer as one continuous system
