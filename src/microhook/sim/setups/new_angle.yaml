# New Angle: the FME holder rotated by 20 deg about R's Z.
inherits: standard
name: new_angle
description: Electrode holder rotated 20 deg about R's Z.
fme:
  holder_angle_deg: 20.0
  holder_angle_jitter_deg: 2.0
