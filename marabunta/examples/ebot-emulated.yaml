# A robot on the `ebot` body backed by the emulated eBot firmware: the driver, the Kalman
# localiser and the heading PID run for real; only the physics is simulated.
#   marabunta tune --config ebot-emulated.yaml   # relay tuning; rewrites ebot-gains.yaml
#   marabunta run  --config ebot-emulated.yaml --duration 10
# For a real eBot, drop `emulate` and set `port` (e.g. /dev/rfcomm0), then tune it.
robot:
  id: 3
  role: follower
swarm:
  size: 11
  key_file: swarm.key    # marabunta keygen swarm.key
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
    emulate: true        # start the emulated firmware on a pty (python -m ...ebot_firmware)
    wheel_base: 0.1      # m
    top_speed: 0.3       # m/s at a wheel command of ±1
    max_turn_rate: 4.0   # rad/s, the heading PID's output limit
    gains_file: ebot-gains.yaml   # written by `marabunta tune`; read at start-up
log:
  dir: logs
