# The leader of the paper's experiment: rotates at a fixed frequency, ignores everyone.
robot:
  id: 0
  role: leader
swarm:
  size: 11
  key_file: swarm.key
  # lab_public_key: ...  # for `marabunta serve`: the line of lab.pub (see follower.yaml)
leader:
  frequency: 0.04        # Hz
  initial_heading: 0.0   # degrees
  # or, instead of frequency, a pace that changes (docs/schedule.md):
  # schedule:
  #   - {frequency: 0.02, duration: 100}   # Hz, s
  #   - {frequency: 0.08, duration: 50}
  # schedule_end: repeat                  # repeat | hold (the last step's pace for ever)
control:
  period: 0.1
  cruise_speed: 0.05
network:
  kind: ring
  k: 2
comms:
  backend: udp
body:
  backend: sim
log:
  fsync_interval: 1.0    # log.dir unset: the service's /var/log/marabunta/<id>, else logs/
