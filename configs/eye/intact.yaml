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
  # Drawn per eye seed (retnav.sim.variation): the pipe's tip on the left at an azimuth in
  # azimuth_deg (0 = image right), radius_mm off axis, height_mm above the retina, aimed
  # within aim_radius_mm of the pole. Set position_mm/target_mm to fix one pose for all eyes.
  position_mm: null
  target_mm: null
  azimuth_deg: [145.0, 215.0]
  radius_mm: [4.5, 7.0]
  height_mm: [6.0, 9.0]
  aim_radius_mm: 1.0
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
# Per-eye appearance, drawn per seed: factors (offset for haze) in [low, high].
variation:
  brightness: [0.8, 1.2]
  vessel_contrast: [0.6, 1.3]
  pigment: [0.8, 1.15]
  haze: [0.0, 0.05]
  magnification: [0.97, 1.03]
