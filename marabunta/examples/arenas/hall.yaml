# An arena for area coverage (docs/arena.md): a 5 x 4 m hall with two pillars; the robots
# start in one corner and spread over it with the behaviour's defaults.  Try:
#   marabunta swarm --behaviour area_coverage --robots 11 --duration 80 \
#       --arena marabunta/examples/arenas/hall.yaml
bounds: [0, 0, 5, 4]          # walls: xmin, ymin, xmax, ymax (m)
start: [0.2, 0.2, 2.0, 2.0]   # where the mock swarm places the robots
obstacles:
  - point: [3.5, 2.5]         # pillars: a disc of radius m
    radius: 0.25
  - point: [1.5, 3.0]
    radius: 0.2
