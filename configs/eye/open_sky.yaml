# Open-sky porcine eye: cornea and lens removed, sharp view, light pipe on the right.
defaults:
  - eye_schema
  - _self_
kind: open_sky
seed: 0
incision_azimuth_deg: -100.0
light:
  position_mm: [6.0, 0.5, 7.5]
  target_mm: [0.0, 0.0, 0.0]
  aperture_radius_mm: 0.2
  intensity: 1.0
  cone_half_angle_deg: 35.0
  ambient: 0.25
optics:
  mm_per_px: 0.025
  k1: 0.0
  k2: 0.0
  haze: 0.0
  haze_per_min: 0.0
  blur_px: 0.0
  blur_px_per_min: 0.0
  contrast: 1.0
  floaters: 0
  vignette_radius: 0.0
  minutes_since_preparation: 0.0
