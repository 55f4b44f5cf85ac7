# Parameters for the piezoworm_ros nodes, one section per node name:
#   ros2 run piezoworm_ros axis_node --ros-args -r __node:=x --params-file config/stage.yaml
#   ros2 run piezoworm_ros axis_node --ros-args -r __node:=y --params-file config/stage.yaml
#   ros2 run piezoworm_ros stage_node --ros-args -r __node:=stage --params-file config/stage.yaml
# "/**" holds what every node shares; a node's own section below overrides it.
/**:
  ros__parameters:
    use_sim_time: false                 # every node runs on the system clock (the stage and the axes compare stamps)
x:
  # axis_node (issue 4), axis x: the node's defaults, SI units. "startup only"
  # parameters are read once; changing one at runtime is refused with a reason.
  ros__parameters:
    backend: "sim"                      # axis backend: sim (the simulated plant) or device (the I/O device); startup only
    sample_rate_hz: 10000.0             # control sample rate, Hz (AxisParameters.sample_rate); startup only
    batch_period: 0.01                  # wall-clock period of the loop batches (each one publishes ~/state as it ends), s; startup only
    idle_batch_period: 0.05             # period of the loop batches while the axis rests, s (a command wakes the loop); startup only
    autostart: true                     # walk the managed node to active at start; false: unconfigured until asked; startup only
    realtime_priority: 10               # SCHED_FIFO priority of the loop thread (1-99), 0 = normal scheduling; startup only
    loop_cpu: -1                        # CPU the loop process is pinned to, -1 = any; startup only
    state_rate_hz: 100.0                # rate of ~/state and /joint_states, Hz
    samples_rate_hz: 50.0               # rate of ~/samples messages (every control sample in order), Hz
    idle_rate_hz: 10.0                  # at rest (holding, no command for 0.5 s): ~/state and ~/samples at this rate (every sample still); any command: full rates at once; 0 = off, Hz
    feedback_rate_hz: 20.0              # rate of move_to feedback, Hz
    travel_min: -0.025                  # soft travel limit, low end, m
    travel_max: 0.025                   # soft travel limit, high end, m
    max_velocity: 0.001                 # default and highest move velocity, m/s
    max_acceleration: 0.05              # move and stop acceleration, m/s^2
    max_jerk: 5.0                       # move jerk, m/s^3
    tolerance: 5.0e-08                  # default move_to tolerance, m
    settle_time: 0.05                   # default move_to settle time, s
    settle_timeout: 2.0                 # move_to aborts if not settled this long after the planned arrival, s
    following_error_limit: 2.0e-05      # following error that faults the axis, m
    stall_time: 0.1                     # window of the stall check, s
    stall_min_error: 1.0e-06            # error above which the stall check runs, m
    join_tolerance: 1.0e-06             # a trajectory that follows another source (hold, move) must start within this of the reference, m
    # require_homing: not set here, so that it follows the backend (true for device, false for sim); startup only
    home_offset: 0.0                    # the axis' zero is this far from the index mark (zero = index + home_offset), m
    homing_velocity: 0.0001             # ~/home search velocity (goal max_velocity 0), m/s; at most max_velocity
    homing_range: 0.03                  # how far ~/home searches for the index mark before it fails, m
    sim:                                # simulated backend (backend: sim)
      load_force: 0.0                   # simulated external force on the slide, N (live)
      seed: 0                           # seed of the simulated encoder noise; startup only
      index_position: 0.001             # where the simulated encoder index mark is on the slide's scale, m; startup only
    device:                             # the I/O device (backend: device; README "Hardware")
      host: "127.0.0.1"                 # I/O device address; startup only
      port: 47000                       # I/O device UDP port; startup only
      channel: ""                       # the axis' channel name on the device ("": the node's name); startup only
      watchdog_timeout: 0.002           # no command for this long: the device's safe state (clamp 0 V), s; startup only
      connect_timeout: 1.0              # wait for the handshake and each request, s (<= 1.5); startup only
      sample_timeout: 0.02              # no SAMPLE for this long faults the axis (link lost), s; startup only
    # Model and controller (piezoworm_ros/core/model/params.py, AxisParameters flat names
    # <group>.<field>); the defaults come from the core, uncomment to override. plant,
    # amplifier, encoder: startup only; regulator, supervisor: applied live.
    # plant:
    #   nu_clamp_mass: 0.045            # mass of the normally-unclamped clamp [kg]
    #   nc_clamp_mass: 0.045            # mass of the normally-clamped clamp [kg]
    #   nu_flexure_stiffness: 37000000.0  # return flexure stiffness, NU clamp [N/m]
    #   nc_flexure_stiffness: 37000000.0  # return flexure stiffness, NC clamp [N/m]
    #   nu_flexure_damping: 258.0       # return flexure damping, NU clamp [N s/m]
    #   nc_flexure_damping: 258.0       # return flexure damping, NC clamp [N s/m]
    #   nu_friction_slope: 0.0533       # NU clamp friction capacity per volt above its threshold [N/V]
    #   nc_friction_slope: -0.0533      # NC clamp friction capacity slope (negative: it grips below its threshold) [N/V]
    #   nu_threshold_voltage: 20.0      # clamp voltage at which the NU clamp starts to grip (gap threshold) [V]
    #   nc_threshold_voltage: 180.0     # clamp voltage at which the NC clamp lets go (gap threshold) [V]
    #   slide_mass: 0.685               # slide plus payload (plus any carried axis) [kg]
    #   extender_stiffness: 38000000.0  # extender piezostack stiffness k_p [N/m]
    #   extender_free_stroke: 1.95e-05  # extender free expansion at max_voltage [m]
    #   max_voltage: 200.0              # piezo voltage of the full free stroke [V]
    #   stick_velocity: 1.0e-06         # relative clamp-slide speed below which a clamp that reaches zero slip is taken as stuck (v_0) [m/s]
    # amplifier:
    #   gain: 20.0                      # amplifier gain from control signal to piezo volts [V/V]
    #   max_output_voltage: 200.0       # amplifier output saturation [V]
    #   clamp_slew_rate: 502654.8245743669  # clamp amplifier slew limit (1 A, 800 Hz full swing: about 0.4 ms for 0-200 V) [V/s]
    #   extender_slew_rate: 502654.8245743669  # extender amplifier slew limit [V/s]
    # encoder:
    #   resolution: 1.0e-08             # encoder resolution (quantisation step) [m]
    #   noise_std: 5.0e-10              # standard deviation of white position noise before quantisation [m]
    # regulator:
    #   gain: 3132000.0                 # regulator gain K (eq. 10), NU clamp engaged [V/m]
    #   numerator_1: -1.5192            # regulator numerator coefficient of z^-1 [1]
    #   numerator_2: 0.5772             # regulator numerator coefficient of z^-2 [1]
    #   denominator_1: -0.8357          # regulator denominator coefficient of z^-1 [1]
    #   denominator_2: -0.1643          # regulator denominator coefficient of z^-2 [1]
    #   feedforward_gain: 0.0           # extender signal per metre of reference change, added to the regulator output (0: the paper; the inverse plant DC gain, 1/0.656 V/um, cancels the tracking lag) [V/m]
    #   feedforward_max_speed: 0.005    # a reference that changes faster than this within one sample is a step: it gets no feedforward and is left to the regulator [m/s]
    # supervisor:
    #   signal_min: 0.0                 # lowest extender signal [V]
    #   signal_max: 10.0                # highest extender signal [V]
    #   lower_limit: 2.0                # initial lower switching limit u_LL [V]
    #   upper_limit: 8.0                # initial upper switching limit u_UL [V]
    #   widened_lower: 0.0              # lower limit after a switch at the lower limit [V]
    #   widened_upper: 10.0             # upper limit after a switch at the upper limit [V]
    #   restore_margin: 1.0             # how far the extender signal must come back inside a widened limit before it is restored [V]
    #   initial_extender_signal: 5.0    # extender signal at start-up [V]
    #   start_on_nu: true               # start with the NU clamp engaged (clamp signal 10 V); false starts on the NC clamp (0 V)
    #   switch_hold_time: 0.0           # after a switch, hold the extender signal and allow no further switch for this long, while both clamps grip (0: the paper) [s]
y:
  # axis_node (issue 4), axis y: the node's defaults, SI units. "startup only"
  # parameters are read once; changing one at runtime is refused with a reason.
  ros__parameters:
    backend: "sim"                      # axis backend: sim (the simulated plant) or device (the I/O device); startup only
    sample_rate_hz: 10000.0             # control sample rate, Hz (AxisParameters.sample_rate); startup only
    batch_period: 0.01                  # wall-clock period of the loop batches (each one publishes ~/state as it ends), s; startup only
    idle_batch_period: 0.05             # period of the loop batches while the axis rests, s (a command wakes the loop); startup only
    autostart: true                     # walk the managed node to active at start; false: unconfigured until asked; startup only
    realtime_priority: 10               # SCHED_FIFO priority of the loop thread (1-99), 0 = normal scheduling; startup only
    loop_cpu: -1                        # CPU the loop process is pinned to, -1 = any; startup only
    state_rate_hz: 100.0                # rate of ~/state and /joint_states, Hz
    samples_rate_hz: 50.0               # rate of ~/samples messages (every control sample in order), Hz
    idle_rate_hz: 10.0                  # at rest (holding, no command for 0.5 s): ~/state and ~/samples at this rate (every sample still); any command: full rates at once; 0 = off, Hz
    feedback_rate_hz: 20.0              # rate of move_to feedback, Hz
    travel_min: -0.025                  # soft travel limit, low end, m
    travel_max: 0.025                   # soft travel limit, high end, m
    max_velocity: 0.001                 # default and highest move velocity, m/s
    max_acceleration: 0.05              # move and stop acceleration, m/s^2
    max_jerk: 5.0                       # move jerk, m/s^3
    tolerance: 5.0e-08                  # default move_to tolerance, m
    settle_time: 0.05                   # default move_to settle time, s
    settle_timeout: 2.0                 # move_to aborts if not settled this long after the planned arrival, s
    following_error_limit: 2.0e-05      # following error that faults the axis, m
    stall_time: 0.1                     # window of the stall check, s
    stall_min_error: 1.0e-06            # error above which the stall check runs, m
    join_tolerance: 1.0e-06             # a trajectory that follows another source (hold, move) must start within this of the reference, m
    # require_homing: not set here, so that it follows the backend (true for device, false for sim); startup only
    home_offset: 0.0                    # the axis' zero is this far from the index mark (zero = index + home_offset), m
    homing_velocity: 0.0001             # ~/home search velocity (goal max_velocity 0), m/s; at most max_velocity
    homing_range: 0.03                  # how far ~/home searches for the index mark before it fails, m
    sim:                                # simulated backend (backend: sim)
      load_force: 0.0                   # simulated external force on the slide, N (live)
      seed: 0                           # seed of the simulated encoder noise; startup only
      index_position: 0.001             # where the simulated encoder index mark is on the slide's scale, m; startup only
    device:                             # the I/O device (backend: device; README "Hardware")
      host: "127.0.0.1"                 # I/O device address; startup only
      port: 47000                       # I/O device UDP port; startup only
      channel: ""                       # the axis' channel name on the device ("": the node's name); startup only
      watchdog_timeout: 0.002           # no command for this long: the device's safe state (clamp 0 V), s; startup only
      connect_timeout: 1.0              # wait for the handshake and each request, s (<= 1.5); startup only
      sample_timeout: 0.02              # no SAMPLE for this long faults the axis (link lost), s; startup only
    # Model and controller (piezoworm_ros/core/model/params.py, AxisParameters flat names
    # <group>.<field>); the defaults come from the core, uncomment to override. plant,
    # amplifier, encoder: startup only; regulator, supervisor: applied live.
    # plant:
    #   nu_clamp_mass: 0.045            # mass of the normally-unclamped clamp [kg]
    #   nc_clamp_mass: 0.045            # mass of the normally-clamped clamp [kg]
    #   nu_flexure_stiffness: 37000000.0  # return flexure stiffness, NU clamp [N/m]
    #   nc_flexure_stiffness: 37000000.0  # return flexure stiffness, NC clamp [N/m]
    #   nu_flexure_damping: 258.0       # return flexure damping, NU clamp [N s/m]
    #   nc_flexure_damping: 258.0       # return flexure damping, NC clamp [N s/m]
    #   nu_friction_slope: 0.0533       # NU clamp friction capacity per volt above its threshold [N/V]
    #   nc_friction_slope: -0.0533      # NC clamp friction capacity slope (negative: it grips below its threshold) [N/V]
    #   nu_threshold_voltage: 20.0      # clamp voltage at which the NU clamp starts to grip (gap threshold) [V]
    #   nc_threshold_voltage: 180.0     # clamp voltage at which the NC clamp lets go (gap threshold) [V]
    #   slide_mass: 0.685               # slide plus payload (plus any carried axis) [kg]
    #   extender_stiffness: 38000000.0  # extender piezostack stiffness k_p [N/m]
    #   extender_free_stroke: 1.95e-05  # extender free expansion at max_voltage [m]
    #   max_voltage: 200.0              # piezo voltage of the full free stroke [V]
    #   stick_velocity: 1.0e-06         # relative clamp-slide speed below which a clamp that reaches zero slip is taken as stuck (v_0) [m/s]
    # amplifier:
    #   gain: 20.0                      # amplifier gain from control signal to piezo volts [V/V]
    #   max_output_voltage: 200.0       # amplifier output saturation [V]
    #   clamp_slew_rate: 502654.8245743669  # clamp amplifier slew limit (1 A, 800 Hz full swing: about 0.4 ms for 0-200 V) [V/s]
    #   extender_slew_rate: 502654.8245743669  # extender amplifier slew limit [V/s]
    # encoder:
    #   resolution: 1.0e-08             # encoder resolution (quantisation step) [m]
    #   noise_std: 5.0e-10              # standard deviation of white position noise before quantisation [m]
    # regulator:
    #   gain: 3132000.0                 # regulator gain K (eq. 10), NU clamp engaged [V/m]
    #   numerator_1: -1.5192            # regulator numerator coefficient of z^-1 [1]
    #   numerator_2: 0.5772             # regulator numerator coefficient of z^-2 [1]
    #   denominator_1: -0.8357          # regulator denominator coefficient of z^-1 [1]
    #   denominator_2: -0.1643          # regulator denominator coefficient of z^-2 [1]
    #   feedforward_gain: 0.0           # extender signal per metre of reference change, added to the regulator output (0: the paper; the inverse plant DC gain, 1/0.656 V/um, cancels the tracking lag) [V/m]
    #   feedforward_max_speed: 0.005    # a reference that changes faster than this within one sample is a step: it gets no feedforward and is left to the regulator [m/s]
    # supervisor:
    #   signal_min: 0.0                 # lowest extender signal [V]
    #   signal_max: 10.0                # highest extender signal [V]
    #   lower_limit: 2.0                # initial lower switching limit u_LL [V]
    #   upper_limit: 8.0                # initial upper switching limit u_UL [V]
    #   widened_lower: 0.0              # lower limit after a switch at the lower limit [V]
    #   widened_upper: 10.0             # upper limit after a switch at the upper limit [V]
    #   restore_margin: 1.0             # how far the extender signal must come back inside a widened limit before it is restored [V]
    #   initial_extender_signal: 5.0    # extender signal at start-up [V]
    #   start_on_nu: true               # start with the NU clamp engaged (clamp signal 10 V); false starts on the NC clamp (0 V)
    #   switch_hold_time: 0.0           # after a switch, hold the extender signal and allow no further switch for this long, while both clamps grip (0: the paper) [s]
stage:
  # stage_node (issue 5); these are the node's defaults. Units SI (m, m/s, s, Hz).
  ros__parameters:
    axes: ["x", "y"]        # axis node names (read-only); StageState.x is the first
    path_speed: 1.0e-4      # m/s along a ~/path
    chunk_period: 0.05      # s between streamed trajectory chunks
    lookahead: 0.5          # s of future points the axes hold (>= 2 chunk_period)
    point_period: 0.001     # s between streamed points
    start_delay: 0.3        # s from a request to its first motion (at least 0.8 of it: the first chunk's lead)
    state_rate_hz: 50.0     # ~/state rate
    idle_rate_hz: 10.0      # ~/state rate while no job or homing ran for 0.5 s (an axis' new mode goes out at once); 0 = off
    axis_timeout: 0.45      # s without /<axis>/state during a job's motion: the axis is lost (fault)
    lone_axis_timeout: 0.35 # s without /<axis>/state during a job's motion while the other axes kept reporting: lost sooner
    tolerance: 1.0e-7       # m, a job has arrived within this distance of its last point
    settle_time: 0.05       # s within tolerance (setpoint exactly the last point) before a job succeeds
    settle_timeout: 2.0     # s after the planned arrival before a job that has not arrived aborts
    approach_dwell: 0.2     # s held at a profile's first point after an approach move
    pair_tolerance: 0.01    # s, largest offset of paired x/y state samples (eq. 11 without ~/samples)
    plan_tolerance: 1.0e-6  # m, a job aborts when an axis' setpoint stays this far off the streamed plan for 0.1 s
    max_clock_offset: 0.02  # s, jobs are refused while an axis' clock offset (state receipt - stamp) exceeds this
    x:
      max_velocity: 1.0e-3      # m/s
      max_acceleration: 1.0e-2  # m/s^2
      max_jerk: 1.0             # m/s^3, 0 = acceleration-limited
      travel_min: -0.025        # m
      travel_max: 0.025         # m
    y:
      max_velocity: 1.0e-3
      max_acceleration: 1.0e-2
      max_jerk: 1.0
      travel_min: -0.025
      travel_max: 0.025
