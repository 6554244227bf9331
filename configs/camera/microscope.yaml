# Fixed top-down microscope camera, 640x480, looking along robot -z.
defaults:
  - camera_schema
  - _self_
width: 640
height: 480
height_mm: 150.0
focus_z_mm: 0.0
dof_blur_px_per_mm: 0.6
noise_std: 1.5
exposure: 1.3
