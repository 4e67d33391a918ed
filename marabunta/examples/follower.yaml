# One robot's marabunta config: a follower of the paper's experiment
# (11 robots, ring network).  Installed as /etc/marabunta/3.yaml by deploy/install-robot.sh.
robot:
  id: 3                  # unique in the swarm; robots sit on the ring in id order
  role: follower         # follower | leader
swarm:
  size: 11               # robot ids are 0 .. size-1 (or list them: ids: [0, 2, 5, ...])
  key_file: swarm.key    # 32-byte hex key shared by the swarm (marabunta keygen swarm.key)
  # lab_public_key: ...  # `marabunta serve` (the service) needs it: the line of lab.pub from
                         # `marabunta keygen --lab lab.key`; the robot obeys only commands
                         # signed by that key's private half, which stays with the lab
leader:                  # the experiment's leader; required for the leader and for k: auto
  frequency: 0.04        # Hz
  initial_heading: 0.0   # degrees
control:
  period: 0.1            # ΔT, seconds between ticks
  cruise_speed: 0.05     # m/s
network:
  kind: ring             # ring | all | explicit
  k: 2                   # ring: even, 2 .. size-1 (size-1 = all-to-all), or auto
  ttl: 1.5               # s of silence before a neighbour leaves the consensus
  clock_window: 1.0      # s a frame's timestamp may be off our clock (sync clocks with NTP)
comms:
  backend: udp           # udp | virtual
  settings:
    mode: multicast      # multicast | broadcast | unicast
    interface: 127.0.0.1 # the LAN address of this robot to span machines
body:
  backend: sim           # the simulated differential drive
  settings:
    time_constant: 0.15  # s, heading response; agent frequency ω0 = 1/τ
# behaviour:             # what the robot does (docs/behaviours.md); left out: heading
#   name: marching       # consensus (leader_rotation for the leader); built in besides:
#   settings: {}         # marching, area_coverage, perimeter_defence, go_to, or a plug-in
log:                     # JSON Lines, one file per robot and run, in log.dir:
  fsync_interval: 1.0    # s between fsyncs (a kill -9 loses nothing written; power loss < 1 s)
  # dir: logs            # default: $LOGS_DIRECTORY (the service's /var/log/marabunta/<id>),
                         # else logs/ beside this file; relative paths are from this file
  # rx_records: summary  # one rx summary per sender every rx_interval s (or: frames)
  # segment_mb: 16       # rotate at this size (MiB) or after segment_hours; gzip closed ones
  # max_mb: 1024         # retention: this robot's logs under dir stay below max_mb + 3 segments
