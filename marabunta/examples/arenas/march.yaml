# An arena for marching (docs/arena.md): a 9 x 5 m room, the swarm starting at its west
# end facing east (swarm --start aligned), three posts in its way and the goal at the
# east end.  Try:
#   marabunta swarm --behaviour marching --robots 11 --duration 120 --start aligned \
#       --behaviour-setting speed=0.1 --behaviour-setting avoidance.near=0.3 \
#       --arena marabunta/examples/arenas/march.yaml
bounds: [0, 0, 9, 5]          # walls: xmin, ymin, xmax, ymax (m)
start: [0.3, 1.5, 1.8, 3.5]   # where the mock swarm places the robots
goal: [7, 0, 9, 5]            # the far side: the result's reached_goal
obstacles:
  - point: [4.0, 2.5]         # posts: a disc of radius m
    radius: 0.15
  - point: [5.5, 1.2]
    radius: 0.15
  - point: [5.5, 3.8]
    radius: 0.15
