# An arena for area coverage (docs/arena.md): a 6 x 5 m room with a dividing wall, a
# pillar and a cupboard; the robots start in one corner and spread.  Try:
#   marabunta swarm --behaviour area_coverage --robots 11 --duration 120 \
#       --behaviour-setting threshold=0.2 --behaviour-setting speed=0.15 \
#       --arena marabunta/examples/arenas/room.yaml
bounds: [0, 0, 6, 5]
start: [0.2, 0.2, 2.2, 2.2]
obstacles:
  - segment: [[3, 0], [3, 2.5]]          # a thin wall from the south wall, half-way up
  - point: [4.5, 3.5]                    # a pillar
    radius: 0.25
  - polygon: [[0, 4.4], [1.5, 4.4], [1.5, 5], [0, 5]]   # a cupboard against the north wall
