# An arena for marching (docs/arena.md): an 8 x 5 m room, the swarm starting at its west
# end facing east (swarm --start aligned), three posts in its way and the goal beyond
# them.  With the behaviour's defaults every robot reaches the goal, none touching a post:
#   marabunta swarm --behaviour marching --robots 11 --duration 120 --start aligned \
#       --arena marabunta/examples/arenas/march.yaml
bounds: [0, 0, 8, 5]          # walls: xmin, ymin, xmax, ymax (m)
start: [0.3, 1.5, 1.5, 3.5]   # where the mock swarm places the robots
goal: [4, 0, 8, 5]            # past the posts: the result's reached_goal
obstacles:
  - point: [2.5, 2.5]         # posts: a disc of radius m
    radius: 0.15
  - point: [3.5, 1.4]
    radius: 0.15
  - point: [3.5, 3.6]
    radius: 0.15
