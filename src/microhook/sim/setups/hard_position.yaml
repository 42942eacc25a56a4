# Hard Position: loop in blocks next to the ROI border (half side 441.6 um), outside the
# Standard region. Left blocks show a long stretch of thread (it runs to +u, towards the
# holder); right blocks show only the loop. Block i is used for seeds i, i+6, ...
inherits: standard
name: hard_position
description: Loop next to the ROI boundary, outside the demonstrations' range.
loop_region:
  mode: blocks
  blocks_um:
    - [-400.0, -340.0, -330.0, -240.0]
    - [330.0, -60.0, 395.0, 60.0]
    - [-400.0, 240.0, -330.0, 340.0]
    - [330.0, 240.0, 395.0, 330.0]
    - [-400.0, -60.0, -330.0, 60.0]
    - [330.0, -340.0, 395.0, -240.0]
