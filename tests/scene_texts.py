"""Small scene files shared by the unit and process tests (the shipped scenes are in scenes/)."""

# 4 × 2 × 2 m, h = 0.1: a block and a low box between the start side and the goal, one passage box.
UNIT_SCENE = """\
schema = 1
name = "unit"
[workspace]
min = [0.0, -1.0, 0.0]
max = [4.0, 1.0, 2.0]
[vehicle]
body_radius = 0.1
safety_margin = 0.05
[grid]
resolution = 0.1
[goal]
center = [3.5, 0.0, 1.0]
radius = 0.3
[[obstacle]]
name = "block"
min = [1.5, -1.0, 0.0]
max = [2.0, 0.2, 2.0]
[[obstacle]]
min = [2.5, 0.4, 0.0]
max = [2.8, 1.0, 1.2]
[[start]]
position = [0.5, 0.0, 1.0]
[[start]]
position = [0.5, 0.5, 0.5]
[[passage]]
name = "gap"
box_min = [1.5, 0.2, 0.0]
box_max = [2.0, 1.0, 2.0]
"""

# 1.6 × 1.2 × 0.8 m, h = 0.1: a wall across x = 0.7..0.9 leaves a gap at y > 0.7, so the route bends through +y
TINY_SCENE = """\
schema = 1
name = "tiny"
[workspace]
min = [0.0, 0.0, 0.0]
max = [1.6, 1.2, 0.8]
[vehicle]
body_radius = 0.05
safety_margin = 0.02
[grid]
resolution = 0.1
[goal]
center = [1.3, 0.3, 0.4]
radius = 0.2
[[obstacle]]
name = "wall"
min = [0.7, 0.0, 0.0]
max = [0.9, 0.7, 0.8]
[[start]]
position = [0.3, 0.3, 0.4]
"""
