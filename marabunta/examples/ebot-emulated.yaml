# A robot on the `ebot` body backed by the emulated eBot firmware: the real eBot driver,
# Kalman localiser and heading PID drive marabunta.emulators.ebot, which the
# body starts as a subprocess on a fresh pty (emulate: true); only the physics is simulated.
#   marabunta keygen swarm.key
#   marabunta tune --config ebot-emulated.yaml   # relay tuning; writes ebot-gains.yaml
#   marabunta run  --config ebot-emulated.yaml --duration 10
# For a real eBot: drop `emulate`, set `port` (Bluetooth RFCOMM, 115200 baud), then tune it.
robot:
  id: 3
  role: follower
swarm:
  size: 11
  key_file: swarm.key    # marabunta keygen swarm.key
  # lab_public_key: ...  # for `marabunta serve`: the line of lab.pub (see follower.yaml)
leader:
  frequency: 0.04        # Hz
control:
  period: 0.1            # s; the heading loop itself runs on every sensor sample (20 Hz)
  cruise_speed: 0.05     # m/s
network:
  kind: ring
  k: 2
comms:
  backend: udp
body:
  backend: ebot
  settings:
    emulate: true        # start the emulated firmware on a pty; port is then ignored
    # emulator_args: [--latency, "0.03", --wheel-tau, "0.05"]   # its dynamics (its docstring)
    port: /dev/rfcomm0   # the real robot's serial port: a path or a pyserial URL
    wheel_base: 0.1      # m
    top_speed: 0.3       # m/s at a wheel command of ±1
    max_turn_rate: 4.0   # rad/s, the heading PID's output limit
    kp: 3.0              # PID Kp·(e + ∫e/Ti + Td·de/dt) until tuned: the original eBot's gains
    ti: 11.0             # s
    td: 0.01             # s
    gains_file: ebot-gains.yaml   # written by `marabunta tune`; used once it exists
    # localiser: {engine: filterpy}     # the same Kalman filter through filterpy (the
    #                                   # reference): scipy loaded, 2x the CPU (README)
    x: 0.0               # initial pose: m, m, degrees (the emulator starts there too)
    y: 0.0
    heading: 0.0
log:
  dir: logs
