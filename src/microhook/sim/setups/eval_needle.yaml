# The evaluation needle: a second needle, different from the demonstration one
# (NeedleConfig defaults), as in the paper's evaluation.
name: eval
body_diameter_um: 110.0
tip_length_um: 320.0
tip_diameter_um: 26.0
point_length_um: 36.0
absorbance: 0.92
specular: 0.5
color: [0.95, 1.0, 1.0]
