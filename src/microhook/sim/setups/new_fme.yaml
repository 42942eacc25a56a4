# New FME: another electrode model: wider, thicker, darker thread with more traces and an
# oval loop.
inherits: standard
name: new_fme
description: A different FME model (loop and thread shape, texture, thickness).
fme:
  loop_inner_diameter_um: 56.0
  loop_outer_diameter_um: 110.0
  loop_aspect: 0.9
  thread_width_um: 95.0
  neck_width_um: 65.0
  thread_curvature_per_mm: -0.2
  thickness_um: 12.0
  absorbance: 0.38
  edge_absorbance: 0.8
  edge_width_um: 4.0
  color: [0.45, 0.72, 0.95]
  texture_contrast: 0.45
  texture_scale_um: 12.0
  trace_count: 6
  trace_width_um: 2.5
