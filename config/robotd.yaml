# robotd configuration. Every key is optional; the defaults are the paper's robot
# (../docs/config.md lists each key). Check a file with: robotd check-config FILE
robot:
  name: rover                 # Zenoh keys are robotd/<name>/...

geometry:
  wheel_radius_m: 0.033       # 6.6 cm wheels
  track_m: 0.175              # left-right wheel distance
  wheelbase_m: 0.15           # front-rear axle distance
  wheels: [FL, FR, RR, RL]    # this order in every array and message

encoders:
  counts_per_rev: 1920        # 16 pulses x 4 edges x 120:1 gearbox
  pins: {FL: [5, 6], FR: [13, 19], RR: [26, 16], RL: [20, 21]}   # BCM (A, B)
  invert: {FL: false, FR: false, RR: false, RL: false}
  glitch_filter_us: 0
  evdev:                      # kernel rotary-encoder overlay (robotd overlays prints the lines)
    devices: {}               # wheel: /dev/input/... path or device name; default by pin A
    batch_s: 0.005            # the reader's sleep between batches (kernel queue: 64 steps)

motors:
  driver: pwm2                # pwm2: (forward, backward) PWM; phase_enable: (phase, enable)
  pins: {FL: [4, 17], FR: [27, 22], RR: [23, 24], RL: [25, 12]}
  invert: {FL: false, FR: false, RR: false, RL: false}
  pwm_frequency_hz: 1000

control:
  rate_hz: 10
  setpoint_rad_s: 6.54        # 200 counts per 0.1 s, 21.6 cm/s forward
  kp: 0.02                    # PI gains, tuned on the simulated robot (docs/gpio.md)
  ki: 0.45
  feedforward: 0.081          # duty per rad/s of set point
  realtime_priority: 10       # SCHED_FIFO for the daemon's threads; 0 = ordinary scheduling

filter:
  # model: skid_steer         # the default; paper = the paper's eqs. 16-17 bit for bit (docs/filters.md)
  kind: ukf
  compare: [kf]
  initial_covariance: 5.0     # scalar = times identity; list = diagonal; or a full matrix
  process_noise: 0.5          # paper model: per step at the nominal rate
  measurement_noise: 0.5      # paper model
  sigma_points: {alpha: 0.1, beta: 2.0, kappa: 0.0}

zenoh:
  mode: peer
  listen: []
  connect: []
  multicast_scouting: null     # null: on unless endpoints are given; true/false to force
  # config_file: /etc/robotd/zenoh.json5   # TLS, user/password, access control

hardware:
  pin_factory: auto           # auto | pigpio | lgpio | mock

commands:
  enabled: false              # commands that move motors are off by default on hardware
  twist: {enabled: false, timeout_s: 0.5}

safety:                       # faults latch and zero every motor; docs/gpio.md
  sign_mismatch_timeout_s: 0.5   # wrong-sign speed this long: reversed:<wheel> (a swapped encoder)
  sign_mismatch_speed_ratio: 0.5 # ...only if |speed| >= ratio x |duty|/feedforward; a wheel sand
                                 # drags back at -2 rad/s under full duty is not a fault (0: any)

sim:                          # the simulated robot (robotd sim, campaigns); docs/simulator.md
  road: normal                # normal | ice | sand | blocked | grid (paper section 6)
  seed: 0                     # same seed, same run, bit for bit (virtual time)
  duration_s: 10
  substeps: 20                # physics steps per control period
