# Open-sky porcine eye: cornea and lens removed, sharp view, light pipe on the right.
defaults:
  - eye_schema
  - _self_
kind: open_sky
seed: 0
incision_azimuth_deg: -100.0
light:
  # Drawn per eye seed (retnav.sim.variation): the pipe's tip on the right at an azimuth in
  # azimuth_deg (0 = image right), radius_mm off axis, height_mm above the retina, aimed
  # within aim_radius_mm of the pole. Set position_mm/target_mm to fix one pose for all eyes.
  position_mm: null
  target_mm: null
  azimuth_deg: [-35.0, 35.0]
  radius_mm: [4.5, 7.0]
  height_mm: [6.0, 9.0]
  aim_radius_mm: 1.0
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
# Per-eye appearance, drawn per seed: factors (offset for haze) in [low, high].
variation:
  brightness: [0.8, 1.2]
  vessel_contrast: [0.6, 1.3]
  pigment: [0.8, 1.15]
  haze: [0.0, 0.05]
  magnification: [0.97, 1.03]
