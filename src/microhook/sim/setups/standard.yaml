# Standard: the demonstrations' conditions. Every other setup inherits from this file.
name: standard
description: Loop randomised over the central region used by the demonstrations.
loop_region:
  mode: uniform
  center_um: [0.0, 0.0]
  half_extent_um: [200.0, 150.0]
