# An arena for marching (docs/arena.md): a 7 x 4 m room, the swarm starting at its west
# end facing east (swarm --start aligned), posts and a block in its way, and the goal
# at the east end.  Try:
#   marabunta swarm --behaviour marching --robots 11 --duration 120 --start aligned \
#       --arena marabunta/examples/arenas/march.yaml
bounds: [0, 0, 7, 4]          # walls: xmin, ymin, xmax, ymax (m)
start: [0.2, 0.6, 1.8, 3.4]   # where the mock swarm places the robots
goal: [5.5, 0, 7, 4]          # the far side: the result's reached_goal
obstacles:
  - point: [3.2, 1.2]         # posts: a disc of radius m
    radius: 0.2
  - point: [3.4, 2.9]
    radius: 0.2
  - polygon: [[4.4, 1.8], [4.8, 1.8], [4.8, 2.3], [4.4, 2.3]]   # a block
