# New Background: blue medical non-woven fabric under the electrode.
inherits: standard
name: new_background
description: Blue non-woven fabric behind the electrode (new texture, contrast and colour).
illumination:
  brightness: 0.72
background:
  kind: fabric
  depth_below_loop_um: 220.0
  color: [0.85, 0.45, 0.08]
  fiber_count: 320
  fiber_diameter_um: 16.0
  fiber_absorbance: 0.45
  tint_absorbance: 0.35
  debris_count: 2
