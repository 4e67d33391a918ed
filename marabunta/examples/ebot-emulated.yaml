# One robot backed by the emulated eBot firmware: the real eBot driver, Kalman localiser
# and heading PID drive marabunta.lab.swarm.ebot_firmware, which the body starts as a
# subprocess on a fresh pty (emulate: true).  `marabunta tune --config` on this file runs
# the relay experiment against that emulator.  For a real eBot: emulate: false and
# port: /dev/rfcomm0 (Bluetooth RFCOMM, 115200 baud).
robot:
  id: 1
  role: follower
swarm:
  size: 2                # this robot and a leader
  key_file: swarm.key    # marabunta keygen swarm.key
leader:
  frequency: 0.04        # Hz
control:
  period: 0.1            # s between ticks; the PID runs once per tick
  cruise_speed: 0.05     # m/s
network:
  kind: all
comms:
  backend: udp
body:
  backend: ebot
  settings:
    emulate: true        # start the emulated firmware as a subprocess; port is then ignored
    # emulator_args: [--latency, "0.03", --wheel-tau, "0.05"]   # its dynamics (see its docs)
    port: /dev/rfcomm0   # the real robot's serial port (a path or a pyserial URL)
    wheel_base: 0.1      # m
    top_speed: 0.3       # m/s at a wheel command of ±1
    max_turn_rate: 4.0   # rad/s, the PID's output limit
    kp: 3.0              # heading PID, Kp·(e + ∫e/Ti + Td·de/dt); the original eBot gains
    ti: 11.0             # s
    td: 0.01             # s
    # gains_file: ebot-gains.yaml   # kp, ti, td from a file instead (relative to this one)
    x: 0.0               # initial pose: m, m, degrees (the emulator starts there too)
    y: 0.0
    heading: 0.0
log:
  dir: logs
