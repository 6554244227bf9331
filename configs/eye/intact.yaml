# Intact porcine eye seen through cornea and a wide-angle lens: barrel distortion, lower
# contrast, corneal haze and blur growing with the minutes since preparation, vitreous
# floaters, the pupil's vignette; a brighter light pipe on the left.
defaults:
  - eye_schema
  - _self_
kind: intact
seed: 0
incision_azimuth_deg: -80.0
light:
  position_mm: [-6.0, 0.5, 7.5]
  target_mm: [0.0, 0.0, 0.0]
  aperture_radius_mm: 0.2
  intensity: 1.6
  cone_half_angle_deg: 35.0
  ambient: 0.12
optics:
  mm_per_px: 0.022
  k1: -0.12
  k2: 0.02
  haze: 0.10
  haze_per_min: 0.004
  blur_px: 0.7
  blur_px_per_min: 0.02
  contrast: 0.8
  floaters: 7
  vignette_radius: 0.62
  minutes_since_preparation: 20.0
